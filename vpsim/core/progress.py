"""Progress bars for the long steps, shown the same way everywhere.

A bar goes to stderr while stderr is a terminal and the ``vpsim.core.progress`` logger shows INFO
(the command line sets it to WARNING for ``-q``); in pipes and log files the stages' log lines
tell the same story.
"""

from __future__ import annotations

import logging

from tqdm import tqdm


def progress(total: int | None, desc: str, unit: str) -> tqdm:
    """A tqdm bar of ``total`` ``unit``s named ``desc``; use it as a context manager."""
    quiet = not logging.getLogger(__name__).isEnabledFor(logging.INFO)
    return tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                disable=True if quiet else None)

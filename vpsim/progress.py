"""Progress bars for the long steps, shown the same way everywhere.

A bar goes to stderr while stderr is a terminal and the ``vpsim`` logger shows INFO (hidden by
``-q`` and in pipes and log files, where the stages' log lines tell the same story).
"""

from __future__ import annotations

import logging

from tqdm import tqdm


def progress(total: int | None, desc: str, unit: str) -> tqdm:
    """A tqdm bar of ``total`` ``unit``s named ``desc``; use it as a context manager."""
    quiet = not logging.getLogger("vpsim").isEnabledFor(logging.INFO)
    return tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                disable=True if quiet else None)

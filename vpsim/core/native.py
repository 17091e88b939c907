"""What C and C++ code (COLMAP, HiGHS, PyBullet) writes on the process's file descriptors 1
and 2, bypassing Python: sent to a file, or dropped, for the length of a block."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def native_output_to(path: str | Path, fds: tuple[int, ...] = (1, 2),
                     keep_python_stderr: bool = False) -> Iterator[None]:
    """Append what is written to the file descriptors ``fds`` during the block to ``path``
    (``os.devnull`` drops it). With ``keep_python_stderr`` Python's ``sys.stderr`` (progress
    bars made in the block) still writes to the original stderr. Where the descriptors cannot
    be duplicated (no real stdout), the block runs with nothing redirected."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved: list[tuple[int, int]] = []
    with open(path, "ab") as handle:
        try:
            try:
                for fd in fds:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(handle.fileno(), fd)
            except OSError:
                pass  # the restore below undoes what was done
            if keep_python_stderr and 2 in dict(saved):
                encoding = getattr(sys.stderr, "encoding", None) or "utf-8"
                with (open(dict(saved)[2], "w", encoding=encoding, errors="replace",
                           closefd=False) as stderr, contextlib.redirect_stderr(stderr)):
                    yield
            else:
                yield
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)

"""Where a stage's time goes: the wall-clock and CPU seconds of each of its steps.

CPU seconds are the process's user + system time over all its threads, plus that of the
child processes it waited for during the step (a worker pool shut down inside the step), so
``cpu_s / wall_s`` is how many cores the step kept busy (2.0: both of a 2-core machine).
Stages write both dictionaries into their records ("timings_s", "cpu_s"), and
``scripts/profile_run.py`` reads them back.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator


def cpu_seconds() -> float:
    """User + system CPU seconds of this process (all threads) and its waited-for children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class StepTimes:
    """The wall-clock (``wall_s``) and CPU (``cpu_s``) seconds of named steps; a step timed
    more than once adds up. ``steps`` names the steps shown at 0.0 until they are timed.
    ``cpu_clock`` times the steps' CPU (default the whole process's, :func:`cpu_seconds`;
    ``time.thread_time`` for steps run on several threads at once, each its own thread's);
    ``total`` is always the process's."""

    def __init__(self, steps: tuple[str, ...] = (),
                 cpu_clock: Callable[[], float] | None = None) -> None:
        self.wall_s: dict[str, float] = dict.fromkeys(steps, 0.0)
        self.cpu_s: dict[str, float] = dict.fromkeys(steps, 0.0)
        self._cpu_clock = cpu_clock or cpu_seconds
        self._start = (time.perf_counter(), cpu_seconds())

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        """Time the block as step ``name`` (added to what it already had)."""
        wall, cpu = time.perf_counter(), self._cpu_clock()
        try:
            yield
        finally:
            self.wall_s[name] = self.wall_s.get(name, 0.0) + time.perf_counter() - wall
            self.cpu_s[name] = self.cpu_s.get(name, 0.0) + self._cpu_clock() - cpu

    def total(self, name: str = "total") -> None:
        """Record the time since this object was made as step ``name``."""
        self.wall_s[name] = time.perf_counter() - self._start[0]
        self.cpu_s[name] = cpu_seconds() - self._start[1]

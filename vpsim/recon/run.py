"""One reconstruction run: the context that its steps (vpsim.recon.sfm, vpsim.recon.align,
the dense step of vpsim.recon.stage) share, read and fill."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from vpsim.core.native import native_output_to
from vpsim.core.records import ReconSummary
from vpsim.core.settings import ReconSettings
from vpsim.core.timing import StepTimes
from vpsim.recon.flight import Flight, FlightImage

#: ``dense(reconstruction_world, image_dir, mask_paths, out_dir, settings, times=)`` ->
#: (points (N, 3) float64, colours (N, 3) uint8) or None: a dense stereo step
#: (vpsim.recon.mvs.dense_cpu, vpsim.recon.mvs_cuda.dense_cuda), its sub-steps timed in
#: ``times`` (vpsim.core.timing.StepTimes) as "dense.<step>"
DenseFn = Callable[..., "tuple[np.ndarray, np.ndarray] | None"]
#: the steps timed in summary.json's "timings_s" (wall s) and "cpu_s" (CPU s), in its order
TIMED_STEPS = ("extraction", "matching", "mapping", "alignment", "dense", "total")


@dataclass
class Run:
    """One reconstruction of a flight into an output folder: what every step reads (flight,
    folder, settings, dense step) and what they fill (summary.json, the step times it holds)."""

    flight: Flight
    out: Path
    settings: ReconSettings
    dense: DenseFn | None
    summary: ReconSummary = field(default_factory=ReconSummary)
    times: StepTimes = field(default_factory=lambda: StepTimes(TIMED_STEPS))

    @property
    def db_path(self) -> Path:
        """COLMAP's database."""
        return self.out / "database.db"

    @property
    def log_path(self) -> Path:
        """COLMAP's own log."""
        return self.out / "colmap.log"

    @cached_property
    def by_name(self) -> dict[str, FlightImage]:
        """The flight's images by name."""
        return {im.name: im for im in self.flight.images}

    @contextlib.contextmanager
    def colmap_log(self) -> Iterator[None]:
        """Send COLMAP's (glog's) output on fds 1 and 2 to colmap.log during the block."""
        with native_output_to(self.log_path, keep_python_stderr=True):
            yield

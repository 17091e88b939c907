"""The reconstruct stage: rebuild the target from a flight folder with pycolmap (CPU).

Mode "sfm": structure from motion (:mod:`vpsim.recon.sfm`: SIFT extraction with the flight's
exact K held fixed, exhaustive or telemetry-spatial matching, incremental mapping; the largest
model is kept), aligned to the world frame with a robust Sim3 from its camera centres to the
TELEMETRY positions (never the true poses), its rotation refined with the telemetry attitudes
(:mod:`vpsim.recon.align`). Mode "known-poses": every image at its telemetry pose, matched
features triangulated, no pose refinement. Optionally a dense stereo callable adds dense points
(:func:`dense_backend` picks :func:`vpsim.recon.mvs.dense_cpu` or
:func:`vpsim.recon.mvs_cuda.dense_cuda`).

The steps share one :class:`vpsim.recon.run.Run`. Writes into the output folder: database.db,
pairs.txt (the image pairs matched), sparse/ (COLMAP binary model, world frame), sparse.ply,
points.ply (dense points when there are some, else the sparse ones), colmap.log (COLMAP's own
log) and summary.json (last, also after a failure).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.records import ReconSummary
from vpsim.core.settings import ReconSettings
from vpsim.recon import sfm
from vpsim.recon.align import align
from vpsim.recon.flight import load_flight
from vpsim.recon.model import model_points, write_points_ply
from vpsim.recon.run import DenseFn, Run

log = logging.getLogger(__name__)

RECON_ALGORITHM_VERSION = 5
OUTPUTS = ("database.db", "pairs.txt", "sparse", "sparse.ply", "points.ply")  # in "outputs"
#: removed before a run: what a run writes, bar the model and points
STALE = ("database.db", "database.db-wal", "database.db-shm", "summary.json", "pairs.txt",
         sfm.CHUNK_FILE)


class ReconstructionFailed(Exception):
    """Too few images registered (or no points): summary.json records the reason."""


# -- the stage ---------------------------------------------------------------------------
def run_reconstruction(flight_dir: Path, out_dir: Path, settings: ReconSettings,
                       dense: DenseFn | None = None) -> Path:
    """Rebuild the target from a flight folder; write ``out_dir`` and return its summary.json.

    Skipped when summary.json is current (same captures.json, images present, settings).
    Raises InputError when ``flight_dir`` is not a flight, ReconstructionFailed (after writing
    summary.json with its "failure") when fewer than ``settings.min_registered`` images
    register. ``dense(reconstruction_world, image_dir, mask_paths, out_dir, settings)`` may
    return (points (N, 3) float64, colours (N, 3) uint8) for points.ply.
    """
    settings.validate()
    flight = load_flight(flight_dir)
    out_dir = Path(out_dir)
    summary_path = out_dir / ReconSummary.FILE
    dense_on = dense is not None and settings.dense != "off"
    input_hash = artifacts.settings_hash(
        flight.path, dataclasses.asdict(settings), RECON_ALGORITHM_VERSION,
        [im.name for im in flight.images],
        getattr(dense, "__qualname__", type(dense).__name__) if dense_on else None)
    record = ReconSummary.current(summary_path, input_hash, "reconstruction")
    if record is not None and is_complete(record, out_dir):
        if record.failure:
            raise ReconstructionFailed(record.failure)
        return summary_path
    out_dir.mkdir(parents=True, exist_ok=True)
    run = Run(flight, out_dir, settings, dense if dense_on else None)
    run.summary = _new_summary(run, input_hash)
    return _reconstruct(run)


def is_complete(record: ReconSummary, out_dir: Path) -> bool:
    """Whether a current summary.json ``record`` in ``out_dir`` needs no rerun: a recorded
    failure (too few images registered: the same inputs fail the same way), or a finished
    reconstruction with sparse/ and points.ply, whose dense step, when it ran, did not fail
    (a failed step may be transient: it is tried again)."""
    if record.failure:
        return True
    if (record.dense or {}).get("error"):
        log.info("the dense step failed last time (%s): reconstructing again",
                 record.dense["error"])
        return False
    return (out_dir / "sparse").is_dir() and (out_dir / "points.ply").is_file()


def dense_backend(settings: ReconSettings) -> tuple[ReconSettings, DenseFn | None]:
    """Resolve ``dense``: the settings with the method actually used, and the dense stereo
    function (COLMAP's CUDA PatchMatch when pycolmap has CUDA, else the CPU multi-view stereo
    on OpenCV) or None for off."""
    choice = settings.dense
    if choice == "off":
        return settings, None
    import pycolmap

    if choice == "cuda" and not pycolmap.has_cuda:
        raise InputError("dense = cuda: this pycolmap was built without CUDA (install "
                         "pycolmap-cuda12 on a machine with an NVIDIA GPU), use dense = cpu")
    if choice == "cuda" or (choice == "auto" and pycolmap.has_cuda):
        from vpsim.recon.mvs_cuda import dense_cuda

        return dataclasses.replace(settings, dense="cuda"), dense_cuda
    from vpsim.recon.mvs import dense_cpu

    return dataclasses.replace(settings, dense="cpu"), dense_cpu


# -- the run ------------------------------------------------------------------------------
def _new_summary(run: Run, input_hash: str) -> ReconSummary:
    """summary.json before the steps fill it: nothing registered yet (its "timings_s" and
    "cpu_s" are the run's step times, filled as the steps go)."""
    s, flight = run.settings, run.flight
    return ReconSummary(
        flight=artifacts.relative_path(flight.path.parent, run.out), mode=s.mode,
        n_images=flight.n_listed, n_usable=len(flight.images), registered=0,
        registered_names=[], unregistered_names=[im.name for im in flight.images],
        missing_images=list(flight.missing), n_points=0, models=[],
        dense={"method": "off" if s.dense == "off" else "none", "n_points": 0},
        timings_s=run.times.wall_s, cpu_s=run.times.cpu_s,
        settings=dataclasses.asdict(s), input_hash=input_hash,
        colmap_log=run.log_path.name)


def _reconstruct(run: Run) -> Path:
    """Run the steps into ``run.out``; return summary.json's path (written last)."""
    import pycolmap

    s, flight = run.settings, run.flight
    for stale in STALE:
        (run.out / stale).unlink(missing_ok=True)
    run.log_path.write_text(f"vpsim reconstruct {flight.path} ({s.mode})\n", encoding="utf-8")
    pycolmap.set_random_seed(s.seed)
    if len(flight.images) < s.min_registered:
        _fail(run, f"only {len(flight.images)} usable image(s) in the flight, fewer than "
                   f"min_registered = {s.min_registered}")
    sfm.extract(run)
    sfm.match(run)
    rec = _sfm_model(run) if s.mode == "sfm" else _known_poses_model(run)
    _write_outputs(run, rec)
    run.times.total()
    run.summary.outputs = artifacts.output_digests(
        run.out, [run.out / name for name in OUTPUTS if (run.out / name).exists()])
    path = run.summary.write(run.out / ReconSummary.FILE)
    log.info("reconstruction: %d of %d images registered, %d points, %.2f px; %.1f s",
             run.summary.registered, len(flight.images), run.summary.n_points,
             run.summary.mean_reprojection_error_px or 0.0, run.times.wall_s["total"])
    return path


def _sfm_model(run: Run) -> Any:
    """Mode "sfm": the largest model of incremental mapping, aligned to the world frame."""
    s = run.settings
    rec = sfm.map_images(run)
    sfm.record_model(run, rec)
    if rec is None or rec.num_reg_images() < s.min_registered:
        got = 0 if rec is None else rec.num_reg_images()
        _fail(run, f"only {got} of {len(run.flight.images)} images registered, fewer than "
                   f"min_registered = {s.min_registered}")
    if not align(run, rec):
        _fail(run, "no robust Sim3 from the registered cameras to the telemetry positions")
    return rec


def _known_poses_model(run: Run) -> Any:
    """Mode "known-poses": the points triangulated at the telemetry poses."""
    rec = sfm.triangulate(run)
    sfm.record_model(run, rec)
    if rec.num_points3D() == 0:
        _fail(run, "no points triangulated from the telemetry poses")
    return rec


def _fail(run: Run, reason: str) -> NoReturn:
    """Record ``reason`` in summary.json (the model and points removed) and raise
    ReconstructionFailed."""
    run.summary.failure = reason
    run.times.total()
    for stale in ("sparse", "sparse.ply", "points.ply"):
        target = run.out / stale
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink(missing_ok=True)
    run.summary.write(run.out / ReconSummary.FILE)
    log.error("reconstruction failed: %s", reason)
    raise ReconstructionFailed(reason)


# -- outputs ------------------------------------------------------------------------------
def _write_outputs(run: Run, rec: Any) -> None:
    """sparse/ and sparse.ply from the world-frame model ``rec``; points.ply from the dense
    step, or a copy of the sparse points when there is none (or it gave none)."""
    points, colours = model_points(rec)
    _write_sparse(run.out, rec)
    write_points_ply(run.out / "sparse.ply", points, colours)
    dense = _densify(run, rec) if run.dense is not None else None
    if dense is not None:
        write_points_ply(run.out / "points.ply", *dense)
        run.summary.points = "points.ply (dense)"
    else:
        write_points_ply(run.out / "points.ply", points, colours)
        run.summary.points = "points.ply (a copy of sparse.ply)"


def _write_sparse(out: Path, rec: Any) -> None:
    """The model into ``out``/sparse (COLMAP binary), replacing the old one at once."""
    sparse_tmp = out / ".sparse.part"
    shutil.rmtree(sparse_tmp, ignore_errors=True)
    sparse_tmp.mkdir()
    rec.write_binary(str(sparse_tmp))
    sparse = out / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    os.replace(sparse_tmp, sparse)


def _densify(run: Run, rec: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The dense step: points (N, 3) float64 and colours (N, 3) uint8, None when it gave none
    or failed (the error is recorded in the summary's "dense"; the sparse model stays
    usable)."""
    record = run.summary.dense
    record["method"] = _dense_method(run.dense, run.settings)
    log.info("dense: %s multi-view stereo", record["method"])
    with run.times.step("dense"):
        masks = {im.name: im.mask for im in run.flight.images if im.mask is not None}
        try:
            result = run.dense(rec, run.flight.image_dir, masks, run.out, run.settings,
                               times=run.times)
        except Exception as exc:  # the sparse model stays usable
            log.exception("dense stereo failed; points.ply holds the sparse points")
            record["error"] = f"{type(exc).__name__}: {exc}"
            result = None
    dense = None
    if result is not None:
        points = np.asarray(result[0], np.float64).reshape(-1, 3)
        colours = np.asarray(result[1], np.uint8).reshape(-1, 3)
        if len(points):
            dense = points, colours
    record["n_points"] = 0 if dense is None else len(dense[0])
    log.info("dense: %d points in %.1f s", record["n_points"], run.times.wall_s["dense"])
    return dense


def _dense_method(dense: DenseFn, settings: ReconSettings) -> str:
    method = getattr(dense, "method", None)
    if method in ("cpu", "cuda"):
        return method
    if settings.dense in ("cpu", "cuda"):
        return settings.dense
    name = getattr(dense, "__name__", "")
    return "cuda" if "cuda" in name else "cpu"

"""Structure from motion with pycolmap (CPU), the steps of a reconstruction :class:`Run`.

SIFT extraction (one shared camera, the flight's exact K held fixed), exhaustive or
telemetry-spatial matching (the pairs in pairs.txt), then either incremental mapping (mode
"sfm": the largest model is kept) or triangulation at the telemetry poses (mode "known-poses",
no pose refinement). Extraction, matching and mapping each show a progress bar; COLMAP's own
output goes to colmap.log.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import re
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

from vpsim.core import artifacts
from vpsim.core.progress import progress
from vpsim.recon.overlap import predicted_pairs
from vpsim.recon.run import Run

if TYPE_CHECKING:
    from tqdm import tqdm

log = logging.getLogger(__name__)

SPATIAL_NEIGHBOURS = 12  # spatial matching: each image with its k nearest (telemetry) images
MATCH_CHUNKS = 6  # matching runs in about this many calls, for its progress bar ...
MIN_CHUNK_PAIRS = 25  # ... of at least this many pairs each (each call costs ~0.7 s)
EXTRACTED_LINE = r"Processed file \[(\d+)/\d+\]"  # COLMAP's log line per image extracted
CHUNK_FILE = ".pairs.chunk.txt"  # the pairs of the matching call in progress


# -- extraction -------------------------------------------------------------------------------

def extract(run: Run) -> None:
    """SIFT features of every image into the database, with one shared camera."""
    import pycolmap

    flight = run.flight
    log.info("extraction: SIFT features of %d images (up to %d each)",
             len(flight.images), run.settings.max_features)
    with run.times.step("extraction"):
        options = pycolmap.FeatureExtractionOptions()
        options.sift.max_num_features = run.settings.max_features
        options.sift.first_octave = -1 if run.settings.sift_upsampling else 0
        with (run.colmap_log(), progress(len(flight.images), "extraction", "image") as bar,
              _log_progress(run.log_path, EXTRACTED_LINE, bar)):
            pycolmap.extract_features(run.db_path, flight.image_dir,
                                      image_names=[im.name for im in flight.images],
                                      camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=_camera_options(run),
                                      extraction_options=options)
        with pycolmap.Database.open(run.db_path) as db:
            n_keypoints = db.num_keypoints()
            n_db = db.num_images()
        if n_db != len(flight.images):
            log.warning("COLMAP read %d of %d images (see %s)", n_db, len(flight.images),
                        run.log_path)
    run.summary.n_keypoints = n_keypoints
    log.info("extraction: %d keypoints in %.1f s", n_keypoints, run.times.wall_s["extraction"])


def _camera_options(run: Run) -> Any:
    """COLMAP's image reader options: the flight's camera (PINHOLE, OPENCV with distortion),
    recorded in the summary's "camera"."""
    import pycolmap

    k, dist = run.flight.camera, run.flight.distortion
    # COLMAP puts the top-left pixel centre at (0.5, 0.5), OpenCV at (0, 0)
    params = [k["fx"], k["fy"], k["cx"] + 0.5, k["cy"] + 0.5]
    model = "PINHOLE"
    if dist is not None:
        model = "OPENCV"
        params += [dist["k1"], dist["k2"], 0.0, 0.0]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(repr(float(v)) for v in params)
    run.summary.camera = {"model": model, "width": k["width"], "height": k["height"],
                             "params": params, "refined": False}
    return reader


# -- matching ---------------------------------------------------------------------------------

def match(run: Run) -> None:
    """Match the exhaustive (all i < j) or spatial pairs, listed in pairs.txt, in about
    MATCH_CHUNKS calls of pycolmap.match_image_pairs so that a bar can follow them."""

    method, pairs = _image_pairs(run)
    names = [im.name for im in run.flight.images]
    lines = [f"{names[i]} {names[j]}\n" for i, j in pairs]
    artifacts.write_bytes(run.out / "pairs.txt", "".join(lines).encode("utf-8"))
    with run.times.step("matching"):
        _match_in_chunks(run, lines)
        verified = len(verified_pairs(run.db_path))
    run.summary.matching = {"method": method, "n_pairs": len(pairs),
                               "n_verified_pairs": verified}
    log.info("matching: %d of %d pairs verified in %.1f s", verified, len(pairs),
             run.times.wall_s["matching"])


def verified_pairs(db_path: Path) -> set[frozenset[str]]:
    """The image-name pairs of a COLMAP database with a geometrically verified relation: some
    inliers (num_verified_image_pairs also counts the pairs COLMAP recorded as degenerate,
    with none). Opening a database writes to it: read a finished one from a copy."""
    import pycolmap

    with pycolmap.Database.open(db_path) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    return {frozenset(names[i] for i in pycolmap.pair_id_to_image_pair(int(pair_id)))
            for pair_id, n in zip(pair_ids, inliers, strict=True) if n > 0}


def _image_pairs(run: Run) -> tuple[str, list[tuple[int, int]]]:
    """The matching method ("overlap", "exhaustive" or "spatial", resolving "auto") and its
    image pairs (i < j, indices into the flight's images). "auto": up to exhaustive_max
    images the pairs that can overlap (vpsim.recon.overlap) where the flight's target is
    known, else all of them; beyond, the spatial pairs."""
    s, n = run.settings, len(run.flight.images)
    method = s.matching
    if method == "auto":
        method = "overlap" if n <= s.exhaustive_max else "spatial"
    if method == "overlap":
        pairs = predicted_pairs(run.flight)
        if pairs is not None:
            log.info("matching: the %d of %d pairs that can overlap (the target seen from "
                     "the telemetry poses)", len(pairs), n * (n - 1) // 2)
            return method, pairs
        log.info("matching: the flight's target is not known; all pairs instead")
        method = "exhaustive"
    if method == "exhaustive":
        pairs = list(itertools.combinations(range(n), 2))
        log.info("matching: exhaustive, %d pairs", len(pairs))
    else:
        pairs = spatial_pairs(np.array([im.position for im in run.flight.images]),
                              SPATIAL_NEIGHBOURS)
        log.info("matching: spatial (telemetry positions, %d nearest), %d pairs",
                 SPATIAL_NEIGHBOURS, len(pairs))
    return method, pairs


def _match_in_chunks(run: Run, lines: list[str]) -> None:
    """Match the pairs of ``lines`` ("name_i name_j\\n") a chunk at a time (each written to
    CHUNK_FILE, removed afterwards), ticking a progress bar."""
    import pycolmap

    size = max(MIN_CHUNK_PAIRS, -(-len(lines) // MATCH_CHUNKS))
    chunk_path = run.out / CHUNK_FILE
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(chunk_path)
    try:
        with run.colmap_log(), progress(len(lines), "matching", "pair") as bar:
            for k in range(0, len(lines), size):
                chunk = lines[k:k + size]
                artifacts.write_bytes(chunk_path, "".join(chunk).encode("utf-8"))
                pycolmap.match_image_pairs(run.db_path, pairing_options=pairing)
                bar.update(len(chunk))
    finally:
        chunk_path.unlink(missing_ok=True)


def spatial_pairs(positions: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Pairs (i < j) of images where either is among the other's ``k`` nearest by position
    (N, 3)."""
    positions = np.asarray(positions, float).reshape(-1, 3)
    n = len(positions)
    if n < 2:
        return []
    d = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    np.fill_diagonal(d, np.inf)
    k = min(k, n - 1)
    near = np.argsort(d, axis=1, kind="stable")[:, :k]
    pairs = {(min(i, int(j)), max(i, int(j))) for i in range(n) for j in near[i]}
    return sorted(pairs)


# -- mapping ----------------------------------------------------------------------------------

def map_images(run: Run) -> Any:
    """Incremental SfM: the largest model (pycolmap.Reconstruction, most images then most
    points), None when there is none; the sizes of all in the summary's "models"."""
    import pycolmap

    log.info("mapping: incremental SfM")
    with run.times.step("mapping"):
        work = run.out / ".mapping"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        n = len(run.flight.images)
        try:
            with run.colmap_log(), progress(n, "mapping", "image") as bar:
                def registered(k: int) -> None:  # within n, should a later model start again
                    bar.update(max(0, min(k, n - bar.n)))

                models = pycolmap.incremental_mapping(
                    run.db_path, run.flight.image_dir, work, options=_mapping_options(run),
                    initial_image_pair_callback=lambda: registered(2),
                    next_image_callback=lambda: registered(1))
        finally:
            shutil.rmtree(work, ignore_errors=True)
    sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
    run.summary.models = sizes
    if not models:
        log.warning("mapping: no model in %.1f s", run.times.wall_s["mapping"])
        return None
    rec = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))
    log.info("mapping: %d model(s) %s, the largest with %d of %d images, in %.1f s",
             len(sizes), sizes, rec.num_reg_images(), n, run.times.wall_s["mapping"])
    return rec


def _mapping_options(run: Run) -> Any:
    """COLMAP's incremental pipeline options: seeded, the intrinsics held fixed."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = run.settings.min_registered
    options.random_seed = run.settings.seed
    options.mapper.random_seed = run.settings.seed
    options.triangulation.random_seed = run.settings.seed
    # K is exact (the renderer's): keep it fixed everywhere
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    return options


def triangulate(run: Run) -> Any:
    """Mode "known-poses": the matched features triangulated with every image at its telemetry
    pose (world frame, no pose refinement): the model (pycolmap.Reconstruction)."""
    import pycolmap

    log.info("mapping: triangulation from the telemetry poses (no pose refinement)")
    with run.times.step("mapping"):
        rec = _model_at_telemetry_poses(run)
        work = run.out / ".triangulation"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        try:
            with run.colmap_log():
                rec = pycolmap.triangulate_points(rec, run.db_path, run.flight.image_dir,
                                                  work, clear_points=True,
                                                  options=_mapping_options(run),
                                                  refine_intrinsics=False)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    run.summary.models = [rec.num_reg_images()]
    run.summary.alignment = {"method": "none: the model is built at the telemetry "
                                          "poses (world frame)", "target": "telemetry"}
    log.info("mapping: %d points triangulated in %.1f s", rec.num_points3D(),
             run.times.wall_s["mapping"])
    return rec


def _model_at_telemetry_poses(run: Run) -> Any:
    """A model without points: the database's camera and images, each image (with its
    keypoints) at its telemetry pose."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(run.db_path) as db:
        cameras = db.read_all_cameras()
        if len(cameras) != 1:
            raise RuntimeError(f"expected one shared camera in the database, found "
                               f"{len(cameras)}")
        camera = cameras[0]
        rec.add_camera_with_trivial_rig(camera)
        for db_image in db.read_all_images():
            keypoints = db.read_keypoints(db_image.image_id)[:, :2].astype(np.float64)
            capture = run.by_name[db_image.name]
            image = pycolmap.Image(name=db_image.name, keypoints=keypoints,
                                   camera_id=camera.camera_id, image_id=db_image.image_id)
            pose = pycolmap.Rigid3d(np.hstack([capture.rotation, capture.translation[:, None]]))
            rec.add_image_with_trivial_frame(image, pose)
    return rec


def record_model(run: Run, rec: Any) -> None:
    """The model's registration and point statistics into the summary (nothing for None)."""
    if rec is None:
        return
    registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
    got = set(registered)
    summary, n_points = run.summary, int(rec.num_points3D())
    summary.registered = len(registered)
    summary.registered_names = registered
    summary.unregistered_names = [im.name for im in run.flight.images if im.name not in got]
    summary.n_points = n_points
    summary.mean_reprojection_error_px = (float(rec.compute_mean_reprojection_error())
                                          if n_points else None)
    summary.mean_track_length = float(rec.compute_mean_track_length()) if n_points else None
    if summary.unregistered_names and run.settings.mode == "sfm":
        log.warning("%d image(s) not registered: %s", len(summary.unregistered_names),
                    ", ".join(summary.unregistered_names))


# -- the log's progress -----------------------------------------------------------------------

@contextlib.contextmanager
def _log_progress(path: Path, pattern: str, bar: tqdm, interval_s: float = 0.2) -> Iterator[None]:
    """Advance ``bar`` (a tqdm) while the block runs to the latest count that ``pattern``'s
    first group finds in the lines appended to the log file ``path`` (it must exist) from now
    on, read by a daemon thread every ``interval_s``; when the block returns, the bar ends at
    its total, even if the log was missed."""
    regex = re.compile(pattern.encode("utf-8"))
    stop = threading.Event()
    done = 0

    def follow(handle: BinaryIO) -> None:
        nonlocal done
        rest = b""
        while True:
            stopped = stop.wait(interval_s)
            *lines, rest = (rest + handle.read()).split(b"\n")
            counts = [int(m.group(1)) for line in lines if (m := regex.search(line))]
            if counts and max(counts) > done:
                bar.update(max(counts) - done)
                done = max(counts)
            if stopped:
                return

    with open(path, "rb") as handle:
        handle.seek(0, os.SEEK_END)
        thread = threading.Thread(target=follow, args=(handle,), daemon=True,
                                  name=f"log progress {Path(path).name}")
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
    if bar.total is not None and done < bar.total:
        bar.update(bar.total - done)

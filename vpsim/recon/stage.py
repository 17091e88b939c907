"""The reconstruct stage: rebuild the target from a flight folder with pycolmap (CPU).

Mode "sfm": SIFT extraction (one shared camera, the flight's exact K held fixed), exhaustive
or telemetry-spatial matching, incremental mapping; the largest model is kept and aligned to the
world frame with a robust Sim3 from its camera centres to the TELEMETRY positions (never the
true poses), its rotation refined with the telemetry attitudes. Mode "known-poses": every image
at its telemetry pose, matched features triangulated, no pose refinement. Optionally a dense
stereo callable adds dense points.

Writes into the output folder: database.db, pairs.txt (the image pairs matched), sparse/
(COLMAP binary model, world frame), sparse.ply, points.ply (dense points when there are some,
else the sparse ones), colmap.log (COLMAP's own log) and summary.json (last). Extraction,
matching and mapping each show a progress bar.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from vpsim.core import artifacts
from vpsim.core.camera import camera_centre
from vpsim.core.errors import InputError
from vpsim.core.native import native_output_to
from vpsim.core.progress import progress
from vpsim.core.settings import ReconSettings

if TYPE_CHECKING:
    from tqdm import tqdm

log = logging.getLogger(__name__)

RECON_SCHEMA = artifacts.RECON_SCHEMA
CAPTURES_SCHEMA = artifacts.CAPTURES_SCHEMA
RECON_ALGORITHM_VERSION = 2
SPATIAL_NEIGHBOURS = 12  # spatial matching: each image with its k nearest (telemetry) images
MIN_ALIGNMENT_ERROR_M = 0.05  # Sim3 RANSAC inlier threshold: max(3 x GNSS noise, this)
MATCH_CHUNKS = 6  # matching runs in about this many calls, for its progress bar ...
MIN_CHUNK_PAIRS = 25  # ... of at least this many pairs each (each call costs ~0.7 s)
EXTRACTED_LINE = r"Processed file \[(\d+)/\d+\]"  # COLMAP's log line per image extracted
CHUNK_FILE = ".pairs.chunk.txt"  # the pairs of the matching call in progress
OUTPUTS = ("database.db", "pairs.txt", "sparse", "sparse.ply", "points.ply")  # in "outputs"

DenseFn = Callable[..., "tuple[np.ndarray, np.ndarray] | None"]


class ReconstructionFailed(Exception):
    """Too few images registered (or no points): summary.json records the reason."""


@dataclass(frozen=True)
class FlightImage:
    """One capture of the flight: its name (relative to the image folder), files and the
    telemetry pose (cam_from_world R (3, 3), t (3,); position (3,))."""

    name: str
    image: Path
    mask: Path | None
    position: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class Flight:
    path: Path  # captures.json
    data: dict
    image_dir: Path
    images: list[FlightImage]  # the ones present on disk
    missing: list[str]  # names listed in captures.json but not on disk
    n_listed: int
    camera: dict
    distortion: dict | None
    gnss_noise_m: float
    attitude_noise_deg: float


def load_flight(flight_dir: Path) -> Flight:
    """Read and check a flight folder (or its captures.json); bad input raises InputError."""
    flight_dir = Path(flight_dir)
    path = flight_dir if flight_dir.name == "captures.json" else flight_dir / "captures.json"
    if not path.is_file():
        raise InputError("not a flight folder (no captures.json)", flight_dir)
    data = artifacts.read_record(path, CAPTURES_SCHEMA)
    artifacts.check_outputs(path, data, missing_ok=True)  # missing images are named below
    root = path.parent
    try:
        camera = {k: float(data["camera"][k]) for k in ("fx", "fy", "cx", "cy")}
        camera["width"], camera["height"] = (int(data["camera"]["width"]),
                                             int(data["camera"]["height"]))
        distortion = data.get("distortion") or None
        if distortion is not None:
            distortion = {"k1": float(distortion.get("k1", 0.0)),
                          "k2": float(distortion.get("k2", 0.0))}
        captures = list(data["captures"])
        entries = []
        for capture in captures:
            tel = capture["telemetry"]
            rotation = np.asarray(tel["cam_from_world"]["R"], float).reshape(3, 3)
            translation = np.asarray(tel["cam_from_world"]["t"], float).reshape(3)
            position = np.asarray(tel.get("position", camera_centre(rotation, translation)), float)
            mask = capture.get("mask")
            entries.append((root / capture["image"], root / mask if mask else None,
                            position.reshape(3), rotation, translation))
        recorded = data.get("settings") or {}
        gnss = max(float(recorded.get(key, 0.0) or 0.0)
                   for key in ("gnss_noise_m", "gnss_vertical_noise_m"))
        attitude = recorded.get("attitude_noise_deg")
        attitude = float("inf") if attitude is None else float(attitude)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"captures.json lacks or mangles a field ({exc!r})", path) from exc
    if not entries:
        raise InputError("the flight has no captures (no images at all)", path)
    image_dir = Path(os.path.commonpath([str(e[0].parent) for e in entries]))
    images, missing = [], []
    for image, mask, position, rotation, translation in entries:
        name = image.relative_to(image_dir).as_posix()
        if not image.is_file():
            missing.append(name)
            continue
        images.append(FlightImage(name, image, mask if mask and mask.is_file() else None,
                                  position, rotation, translation))
    if missing:
        log.warning("%d image(s) listed in %s are missing: %s", len(missing), path,
                    ", ".join(missing))
    if not images:
        raise InputError(f"none of the {len(entries)} listed images exists (no images at "
                         f"all)", path)
    names = [im.name for im in images]
    if len(set(names)) != len(names):
        raise InputError("captures.json lists an image twice", path)
    return Flight(path, data, image_dir, images, missing, len(entries), camera, distortion,
                  gnss, attitude)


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
    summary_path = out_dir / "summary.json"
    dense_on = dense is not None and settings.dense != "off"
    input_hash = artifacts.settings_hash(
        flight.path, dataclasses.asdict(settings), RECON_ALGORITHM_VERSION,
        [im.name for im in flight.images],
        getattr(dense, "__qualname__", type(dense).__name__) if dense_on else None)
    record = artifacts.current_record(summary_path, RECON_SCHEMA, input_hash)
    if record is not None and is_complete(record, out_dir):
        log.info("reconstruction is up to date: %s", summary_path)
        if record.get("failure"):
            raise ReconstructionFailed(record["failure"])
        return summary_path
    out_dir.mkdir(parents=True, exist_ok=True)
    return _Run(flight, out_dir, settings, dense if dense_on else None, input_hash).run()


def is_complete(record: dict, out_dir: Path) -> bool:
    """Whether a current summary.json ``record`` in ``out_dir`` needs no rerun: a recorded
    failure (too few images registered: the same inputs fail the same way), or a finished
    reconstruction with sparse/ and points.ply, whose dense step, when it ran, did not fail
    (a failed step may be transient: it is tried again)."""
    if record.get("failure"):
        return True
    if (record.get("dense") or {}).get("error"):
        return False
    return (out_dir / "sparse").is_dir() and (out_dir / "points.ply").is_file()


def load_reconstruction(recon_dir: Path):
    """(summary dict, the sparse model in the WORLD frame — or None after a failure)."""
    recon_dir = Path(recon_dir)
    path = recon_dir / "summary.json"
    summary = artifacts.read_record(path, RECON_SCHEMA,
                                    missing="not a reconstruction folder (no summary.json)")
    artifacts.check_outputs(path, summary)
    if summary.get("failure"):
        return summary, None
    return summary, load_sparse_model(recon_dir)


def load_sparse_model(recon_dir: Path):
    """The sparse model (pycolmap.Reconstruction) in ``recon_dir``/sparse (or its 0/
    subfolder), None when there is none; an unreadable one raises InputError naming it."""
    sparse = Path(recon_dir) / "sparse"
    if not sparse.is_dir():
        return None
    if not (sparse / "images.bin").is_file() and (sparse / "0" / "images.bin").is_file():
        sparse = sparse / "0"
    if not any((sparse / f"images.{ext}").is_file() for ext in ("bin", "txt")):
        return None
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(sparse))
    except Exception as exc:
        raise InputError(f"cannot read the sparse model ({exc})", sparse) from exc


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
        from vpsim.recon.mvs import dense_cuda

        return dataclasses.replace(settings, dense="cuda"), dense_cuda
    from vpsim.recon.mvs import dense_cpu

    return dataclasses.replace(settings, dense="cpu"), dense_cpu


class _Run:
    """One reconstruction of a flight into an output folder."""

    def __init__(self, flight: Flight, out_dir: Path, settings: ReconSettings,
                 dense: DenseFn | None, input_hash: str) -> None:
        self.flight = flight
        self.out = out_dir
        self.settings = settings
        self.dense = dense
        self.input_hash = input_hash
        self.db_path = out_dir / "database.db"
        self.log_path = out_dir / "colmap.log"
        self.timings = {k: 0.0 for k in ("extraction", "matching", "mapping", "alignment",
                                         "dense", "total")}
        self.by_name = {im.name: im for im in flight.images}
        self.summary: dict = {}

    # -- driver ---------------------------------------------------------------------------
    def run(self) -> Path:
        import pycolmap

        start = time.perf_counter()
        s, flight = self.settings, self.flight
        for stale in ("database.db", "database.db-wal", "database.db-shm", "summary.json",
                      "pairs.txt", CHUNK_FILE):
            (self.out / stale).unlink(missing_ok=True)
        self.log_path.write_text(f"vpsim reconstruct {flight.path} ({s.mode})\n",
                                 encoding="utf-8")
        pycolmap.set_random_seed(s.seed)
        self.summary = {
            "schema": RECON_SCHEMA,
            "flight": artifacts.relative_path(flight.path.parent, self.out),
            "mode": s.mode,
            "n_images": flight.n_listed,
            "n_usable": len(flight.images),
            "registered": 0,
            "registered_names": [],
            "unregistered_names": [im.name for im in flight.images],
            "missing_images": list(flight.missing),
            "n_points": 0,
            "mean_reprojection_error_px": None,
            "mean_track_length": None,
            "camera": None,
            "matching": None,
            "models": [],
            "alignment": None,
            "dense": {"method": "off" if s.dense == "off" else "none", "n_points": 0},
            "timings_s": self.timings,
            "failure": None,
            "settings": dataclasses.asdict(s),
            "input_hash": self.input_hash,
            "colmap_log": "colmap.log",
        }
        if len(flight.images) < s.min_registered:
            return self._fail(f"only {len(flight.images)} usable image(s) in the flight, fewer "
                              f"than min_registered = {s.min_registered}", start)
        self._extract()
        self._match()
        if s.mode == "sfm":
            rec = self._map()
            self._record_model(rec)
            if rec is None or rec.num_reg_images() < s.min_registered:
                got = 0 if rec is None else rec.num_reg_images()
                return self._fail(f"only {got} of {len(flight.images)} images registered, "
                                  f"fewer than min_registered = {s.min_registered}", start)
            if not self._align(rec):
                return self._fail("no robust Sim3 from the registered cameras to the "
                                  "telemetry positions", start)
        else:
            rec = self._triangulate()
            self._record_model(rec)
            if rec.num_points3D() == 0:
                return self._fail("no points triangulated from the telemetry poses", start)
        self._write_outputs(rec)
        self.timings["total"] = time.perf_counter() - start
        self.summary["outputs"] = artifacts.output_digests(
            self.out, [self.out / name for name in OUTPUTS if (self.out / name).exists()])
        artifacts.write_json(self.out / "summary.json", self.summary)
        log.info("reconstruction: %d of %d images registered, %d points, %.2f px; %.1f s",
                 self.summary["registered"], len(flight.images), self.summary["n_points"],
                 self.summary["mean_reprojection_error_px"] or 0.0, self.timings["total"])
        return self.out / "summary.json"

    def _fail(self, reason: str, start: float) -> Path:
        self.summary["failure"] = reason
        self.timings["total"] = time.perf_counter() - start
        for stale in ("sparse", "sparse.ply", "points.ply"):
            target = self.out / stale
            if target.is_dir():
                shutil.rmtree(target)
            else:
                target.unlink(missing_ok=True)
        artifacts.write_json(self.out / "summary.json", self.summary)
        log.error("reconstruction failed: %s", reason)
        raise ReconstructionFailed(reason)

    # -- COLMAP steps ---------------------------------------------------------------------
    def _camera_options(self):
        import pycolmap

        k, dist = self.flight.camera, self.flight.distortion
        # COLMAP puts the top-left pixel centre at (0.5, 0.5), OpenCV at (0, 0)
        params = [k["fx"], k["fy"], k["cx"] + 0.5, k["cy"] + 0.5]
        model = "PINHOLE"
        if dist is not None:
            model = "OPENCV"
            params += [dist["k1"], dist["k2"], 0.0, 0.0]
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = ",".join(repr(float(v)) for v in params)
        self.summary["camera"] = {"model": model, "width": k["width"], "height": k["height"],
                                  "params": params, "refined": False}
        return reader

    def _extract(self) -> None:
        import pycolmap

        log.info("extraction: SIFT features of %d images (up to %d each)",
                 len(self.flight.images), self.settings.max_features)
        t = time.perf_counter()
        options = pycolmap.FeatureExtractionOptions()
        options.sift.max_num_features = self.settings.max_features
        with (self._colmap_log(), progress(len(self.flight.images), "extraction", "image") as bar,
              _log_progress(self.log_path, EXTRACTED_LINE, bar)):
            pycolmap.extract_features(self.db_path, self.flight.image_dir,
                                      image_names=[im.name for im in self.flight.images],
                                      camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=self._camera_options(),
                                      extraction_options=options)
        with pycolmap.Database.open(self.db_path) as db:
            n_keypoints = db.num_keypoints()
            n_db = db.num_images()
        if n_db != len(self.flight.images):
            log.warning("COLMAP read %d of %d images (see %s)", n_db, len(self.flight.images),
                        self.log_path)
        self.timings["extraction"] = time.perf_counter() - t
        self.summary["n_keypoints"] = n_keypoints
        log.info("extraction: %d keypoints in %.1f s", n_keypoints, self.timings["extraction"])

    def _match(self) -> None:
        """Match the exhaustive (all i < j) or spatial pairs, listed in pairs.txt, in about
        MATCH_CHUNKS calls of pycolmap.match_image_pairs so that a bar can follow them."""
        import pycolmap

        s, n = self.settings, len(self.flight.images)
        method = s.matching
        if method == "auto":
            method = "exhaustive" if n <= s.exhaustive_max else "spatial"
        if method == "exhaustive":
            pairs = list(itertools.combinations(range(n), 2))
            log.info("matching: exhaustive, %d pairs", len(pairs))
        else:
            pairs = spatial_pairs(np.array([im.position for im in self.flight.images]),
                                  SPATIAL_NEIGHBOURS)
            log.info("matching: spatial (telemetry positions, %d nearest), %d pairs",
                     SPATIAL_NEIGHBOURS, len(pairs))
        names = [im.name for im in self.flight.images]
        lines = [f"{names[i]} {names[j]}\n" for i, j in pairs]
        artifacts.write_bytes(self.out / "pairs.txt", "".join(lines).encode("utf-8"))
        size = max(MIN_CHUNK_PAIRS, -(-len(lines) // MATCH_CHUNKS))
        chunk_path = self.out / CHUNK_FILE
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(chunk_path)
        t = time.perf_counter()
        try:
            with self._colmap_log(), progress(len(lines), "matching", "pair") as bar:
                for k in range(0, len(lines), size):
                    chunk = lines[k:k + size]
                    artifacts.write_bytes(chunk_path, "".join(chunk).encode("utf-8"))
                    pycolmap.match_image_pairs(self.db_path, pairing_options=pairing)
                    bar.update(len(chunk))
        finally:
            chunk_path.unlink(missing_ok=True)
        with pycolmap.Database.open(self.db_path) as db:
            # pairs with a geometrically verified relation (num_verified_image_pairs also
            # counts the pairs COLMAP recorded as degenerate, with no inliers)
            verified = int(np.count_nonzero(db.read_two_view_geometry_num_inliers()[1]))
        self.timings["matching"] = time.perf_counter() - t
        self.summary["matching"] = {"method": method, "n_pairs": len(pairs),
                                    "n_verified_pairs": verified}
        log.info("matching: %d of %d pairs verified in %.1f s", verified, len(pairs),
                 self.timings["matching"])

    def _mapping_options(self):
        import pycolmap

        options = pycolmap.IncrementalPipelineOptions()
        options.min_model_size = self.settings.min_registered
        options.random_seed = self.settings.seed
        options.mapper.random_seed = self.settings.seed
        options.triangulation.random_seed = self.settings.seed
        # K is exact (the renderer's): keep it fixed everywhere
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        options.mapper.abs_pose_refine_focal_length = False
        options.mapper.abs_pose_refine_extra_params = False
        return options

    def _map(self):
        import pycolmap

        log.info("mapping: incremental SfM")
        t = time.perf_counter()
        work = self.out / ".mapping"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        n = len(self.flight.images)
        try:
            with self._colmap_log(), progress(n, "mapping", "image") as bar:
                def registered(k: int) -> None:  # within n, should a later model start again
                    bar.update(max(0, min(k, n - bar.n)))

                models = pycolmap.incremental_mapping(
                    self.db_path, self.flight.image_dir, work, options=self._mapping_options(),
                    initial_image_pair_callback=lambda: registered(2),
                    next_image_callback=lambda: registered(1))
        finally:
            shutil.rmtree(work, ignore_errors=True)
        self.timings["mapping"] = time.perf_counter() - t
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        self.summary["models"] = sizes
        if not models:
            log.warning("mapping: no model in %.1f s", self.timings["mapping"])
            return None
        rec = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))
        log.info("mapping: %d model(s) %s, the largest with %d of %d images, in %.1f s",
                 len(sizes), sizes, rec.num_reg_images(), len(self.flight.images),
                 self.timings["mapping"])
        return rec

    def _triangulate(self):
        import pycolmap

        log.info("mapping: triangulation from the telemetry poses (no pose refinement)")
        t = time.perf_counter()
        rec = pycolmap.Reconstruction()
        with pycolmap.Database.open(self.db_path) as db:
            cameras = db.read_all_cameras()
            if len(cameras) != 1:
                raise RuntimeError(f"expected one shared camera in the database, found "
                                   f"{len(cameras)}")
            camera = cameras[0]
            rec.add_camera_with_trivial_rig(camera)
            for db_image in db.read_all_images():
                keypoints = db.read_keypoints(db_image.image_id)[:, :2].astype(np.float64)
                capture = self.by_name[db_image.name]
                image = pycolmap.Image(name=db_image.name, keypoints=keypoints,
                                       camera_id=camera.camera_id,
                                       image_id=db_image.image_id)
                pose = pycolmap.Rigid3d(np.hstack([capture.rotation,
                                                   capture.translation[:, None]]))
                rec.add_image_with_trivial_frame(image, pose)
        work = self.out / ".triangulation"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        try:
            with self._colmap_log():
                rec = pycolmap.triangulate_points(rec, self.db_path, self.flight.image_dir,
                                                  work, clear_points=True,
                                                  options=self._mapping_options(),
                                                  refine_intrinsics=False)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        self.timings["mapping"] = time.perf_counter() - t
        self.summary["models"] = [rec.num_reg_images()]
        self.summary["alignment"] = {"method": "none: the model is built at the telemetry "
                                               "poses (world frame)", "target": "telemetry"}
        log.info("mapping: %d points triangulated in %.1f s", rec.num_points3D(),
                 self.timings["mapping"])
        return rec

    # -- alignment ------------------------------------------------------------------------
    def _align(self, rec) -> bool:
        """Robust Sim3 from the model's camera centres to the telemetry positions, its rotation
        refined with the telemetry attitudes when the flight records their noise; applied to
        ``rec``. False when there is none."""
        import pycolmap

        t = time.perf_counter()
        images = [rec.image(i) for i in sorted(rec.reg_image_ids())]
        names = [image.name for image in images]
        centres = np.array([image.projection_center() for image in images])
        targets = np.array([self.by_name[n].position for n in names])
        max_error = max(3.0 * self.flight.gnss_noise_m, MIN_ALIGNMENT_ERROR_M)
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = max_error
        ransac.random_seed = self.settings.seed
        method = "pycolmap.align_reconstruction_to_locations (LO-RANSAC)"
        sim = pycolmap.align_reconstruction_to_locations(rec, names, targets, 3, ransac)
        if sim is not None:
            fit = (float(sim.scale), np.asarray(sim.rotation.matrix()),
                   np.asarray(sim.translation).reshape(3))
        else:
            log.warning("pycolmap found no Sim3 alignment; trying RANSAC over Umeyama fits")
            method = "RANSAC over Umeyama fits"
            fit = ransac_sim3(centres, targets, max_error, seed=self.settings.seed)
            if fit is None:
                self.timings["alignment"] = time.perf_counter() - t
                self.summary["alignment"] = {"method": method, "target": "telemetry",
                                             "max_error_m": max_error, "failed": True}
                return False
        scale, rotation, translation = fit
        inliers = np.linalg.norm(centres @ rotation.T * scale + translation - targets,
                                 axis=1) <= max_error
        if np.isfinite(self.flight.attitude_noise_deg) and inliers.sum() >= 3:
            method += " refined with the telemetry attitudes"
            scale, rotation, translation = refine_sim3_with_attitudes(
                centres[inliers], targets[inliers],
                np.array([image.cam_from_world().rotation.matrix() for image, ok
                          in zip(images, inliers, strict=True) if ok]),
                np.array([self.by_name[n].rotation for n, ok
                          in zip(names, inliers, strict=True) if ok]),
                rotation, self.flight.gnss_noise_m, self.flight.attitude_noise_deg)
        rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation),
                                     translation[:, None]))
        aligned = centres @ rotation.T * scale + translation
        residuals = np.linalg.norm(aligned - targets, axis=1)
        inliers = residuals <= max_error
        self.timings["alignment"] = time.perf_counter() - t
        self.summary["alignment"] = {
            "method": method,
            "target": "telemetry",
            "max_error_m": max_error,
            "gnss_noise_m": self.flight.gnss_noise_m,
            "attitude_noise_deg": (self.flight.attitude_noise_deg
                                   if np.isfinite(self.flight.attitude_noise_deg) else None),
            "scale": scale,
            "rotation": rotation,
            "translation": translation,
            "n_inliers": int(inliers.sum()),
            "n_images": len(names),
            "outliers": [n for n, ok in zip(names, inliers, strict=True) if not ok],
            "residuals_m": {"median": float(np.median(residuals)),
                            "max": float(residuals.max()),
                            "per_image": dict(zip(names, residuals.tolist(), strict=True))},
        }
        log.info("alignment: scale %.4g, %d of %d inliers, residual median %.3f m, max %.3f m",
                 scale, inliers.sum(), len(names), np.median(residuals), residuals.max())
        return True

    # -- records and files ----------------------------------------------------------------
    def _record_model(self, rec) -> None:
        if rec is None:
            return
        registered = sorted(rec.image(i).name for i in rec.reg_image_ids())
        got = set(registered)
        self.summary.update({
            "registered": len(registered),
            "registered_names": registered,
            "unregistered_names": [im.name for im in self.flight.images if im.name not in got],
            "n_points": int(rec.num_points3D()),
            "mean_reprojection_error_px": (float(rec.compute_mean_reprojection_error())
                                           if rec.num_points3D() else None),
            "mean_track_length": (float(rec.compute_mean_track_length())
                                  if rec.num_points3D() else None),
        })
        if self.summary["unregistered_names"] and self.settings.mode == "sfm":
            log.warning("%d image(s) not registered: %s", len(self.summary["unregistered_names"]),
                        ", ".join(self.summary["unregistered_names"]))

    def _write_outputs(self, rec) -> None:
        points, colours = model_points(rec)
        sparse_tmp = self.out / ".sparse.part"
        shutil.rmtree(sparse_tmp, ignore_errors=True)
        sparse_tmp.mkdir()
        rec.write_binary(str(sparse_tmp))
        sparse = self.out / "sparse"
        if sparse.exists():
            shutil.rmtree(sparse)
        os.replace(sparse_tmp, sparse)
        write_points_ply(self.out / "sparse.ply", points, colours)
        dense_record = self.summary["dense"]
        dense_points = None
        if self.dense is not None:
            dense_record["method"] = _dense_method(self.dense, self.settings)
            log.info("dense: %s multi-view stereo", dense_record["method"])
            t = time.perf_counter()
            masks = {im.name: im.mask for im in self.flight.images if im.mask is not None}
            try:
                result = self.dense(rec, self.flight.image_dir, masks, self.out, self.settings)
            except Exception as exc:  # the sparse model stays usable
                log.exception("dense stereo failed; points.ply holds the sparse points")
                dense_record["error"] = f"{type(exc).__name__}: {exc}"
                result = None
            self.timings["dense"] = time.perf_counter() - t
            if result is not None:
                dense_points = np.asarray(result[0], np.float64).reshape(-1, 3)
                dense_colours = np.asarray(result[1], np.uint8).reshape(-1, 3)
                if len(dense_points) == 0:
                    dense_points = None
            dense_record["n_points"] = 0 if dense_points is None else len(dense_points)
            log.info("dense: %d points in %.1f s", dense_record["n_points"],
                     self.timings["dense"])
        if dense_points is not None:
            write_points_ply(self.out / "points.ply", dense_points, dense_colours)
            self.summary["points"] = "points.ply (dense)"
        else:
            write_points_ply(self.out / "points.ply", points, colours)
            self.summary["points"] = "points.ply (a copy of sparse.ply)"

    @contextlib.contextmanager
    def _colmap_log(self) -> Iterator[None]:
        """Send COLMAP's (glog's) output on fds 1 and 2 to colmap.log during the block."""
        with native_output_to(self.log_path, keep_python_stderr=True):
            yield


def _dense_method(dense: DenseFn, settings: ReconSettings) -> str:
    method = getattr(dense, "method", None)
    if method in ("cpu", "cuda"):
        return method
    if settings.dense in ("cpu", "cuda"):
        return settings.dense
    name = getattr(dense, "__name__", "")
    return "cuda" if "cuda" in name else "cpu"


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


# -- pure helpers ------------------------------------------------------------------------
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


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t of point sets (N, 3): (s, R (3, 3), t (3,))."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sigma, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    var = (a ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(sigma) @ sign) / var) if var > 0 else 1.0
    return scale, rotation, mu_d - scale * rotation @ mu_s


def ransac_sim3(src: np.ndarray, dst: np.ndarray, max_error: float, seed: int = 0,
                trials: int = 2000) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Robust similarity dst ~ s R src + t (RANSAC over 3-point Umeyama fits, refit on the
    inliers); None when fewer than 3 points agree."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n = len(src)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(trials):
        sample = rng.choice(n, 3, replace=False)
        scale, rotation, t = umeyama(src[sample], dst[sample])
        if not np.isfinite(scale) or scale <= 0:
            continue
        inliers = np.linalg.norm(src @ rotation.T * scale + t - dst, axis=1) <= max_error
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < 3:
        return None
    for _ in range(3):
        scale, rotation, t = umeyama(src[best], dst[best])
        inliers = np.linalg.norm(src @ rotation.T * scale + t - dst, axis=1) <= max_error
        if inliers.sum() < 3 or np.array_equal(inliers, best):
            break
        best = inliers
    return scale, rotation, t


def refine_sim3_with_attitudes(src: np.ndarray, dst: np.ndarray, src_rotations: np.ndarray,
                               dst_rotations: np.ndarray, rotation: np.ndarray,
                               position_noise_m: float, attitude_noise_deg: float,
                               ) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity dst ~ s R src + t from camera centres (N, 3) AND orientations.

    ``src_rotations`` (N, 3, 3) are the model's cam_from_world rotations, ``dst_rotations`` the
    telemetry's (gimbal attitude); after the transform a camera's rotation is R_src R^T, so each
    pair gives R ~ R_dst^T R_src. The rotation is the weighted chordal mean of those N
    estimates (weight 1 / attitude variance each) and of ``rotation``, the centres-only fit
    (weight N x spread^2 / position variance, its information); scale and translation are then
    the least-squares fit of the centres with that rotation fixed. With 32 views, 1 cm GNSS
    noise and 0.1 degree attitude noise this cuts the rotation error about four-fold.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    sigma_p = max(float(position_noise_m), 1e-3)
    sigma_r = np.radians(max(float(attitude_noise_deg), 1e-3))
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    spread2 = float(np.mean(np.sum((dst - mu_d) ** 2, axis=1))) * 2.0 / 3.0
    per_view = np.einsum("nji,njk->ik", dst_rotations, src_rotations)  # sum of R_dst^T R_src
    m = per_view / sigma_r ** 2 + len(src) * spread2 / sigma_p ** 2 * np.asarray(rotation)
    u, _, vt = np.linalg.svd(m)
    refined = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    a = (src - mu_s) @ refined.T
    b = dst - mu_d
    denominator = float(np.sum(a * a))
    scale = float(np.sum(a * b) / denominator) if denominator > 0 else 1.0
    return scale, refined, mu_d - scale * refined @ mu_s


def model_points(rec) -> tuple[np.ndarray, np.ndarray]:
    """The model's 3D points (N, 3) float64 and colours (N, 3) uint8."""
    points = rec.points3D
    if not len(points):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    xyz = np.array([p.xyz for p in points.values()], np.float64)
    rgb = np.array([p.color for p in points.values()], np.uint8)
    return xyz, rgb


def write_points_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> Path:
    """A binary little-endian PLY point cloud (double x, y, z; uchar red, green, blue)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colours = np.asarray(colours, np.uint8).reshape(-1, 3)
    vertex = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"], vertex["green"], vertex["blue"] = colours.T
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return artifacts.write_bytes(path, header.encode("ascii") + vertex.tobytes())


def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The finite points (N, 3) of a point-cloud PLY (written by write_points_ply, or any PLY
    trimesh reads) and their colours (N, 3) uint8, None when it has none; an unreadable file
    raises InputError naming it."""
    import trimesh

    try:
        cloud = trimesh.load(str(path), process=False)
    except Exception as exc:
        raise InputError(f"cannot read the reconstructed points ({exc})", path) from exc
    points = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    colours = getattr(cloud, "colors", None)
    if colours is not None and len(colours) == len(points):
        colours = np.asarray(colours, np.uint8)[:, :3]
    else:
        colours = None
    finite = np.all(np.isfinite(points), axis=1)
    return points[finite], None if colours is None else colours[finite]

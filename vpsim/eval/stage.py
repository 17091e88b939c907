"""The evaluate stage: does the planner's claim hold in the actual reconstruction, patch by patch?

The plan claims every patch it covers is seen by >= gamma selected viewpoints. Here the
reconstructed points (the reconstruction's points.ply, world frame) are compared with the
ground-truth target (the metrics, and how nearest-surface distances are found:
:mod:`vpsim.eval.metrics`):

- accuracy of the points (precision at tau), completeness of the surface (surface samples
  uniform on the target, ground-contact faces excluded), F-score;
- per patch: realised share = share of the patch's surface samples within tau of a point; a
  patch is *realised* when that share is >= 0.5, *claimed* when the plan's patch count >= gamma;
  surface samples are assigned to the patch with the nearest point on patches.ply;
- observing images: registered images whose SfM track points lie on the patch;
- camera poses: registered cameras (sparse/, world frame) against the true poses the flight
  recorded in captures.json;
- the inspection chain: *flown claimed* = the plan's claim recomputed over the viewpoints
  actually captured, at their true poses, with the planner's own visibility model
  (vpsim.plan.visibility; requirement counts as the plan counts them); *inspected* = shown,
  unoccluded, in >= gamma captured images (the renderer's segmentation and depth per patch,
  vpsim.fly.patch_pixels: at least MIN_PIXELS pixels and MIN_SHARE of the patch's projected
  area) at a GSD no coarser than the plan's asked GSD (without one: the GSD at FOD max) and
  within its incidence limit. The chain claimed -> flown -> inspected -> realised says which
  link lost the claimed patches (for gamma = 1 the headline is inspection, for gamma >= 2
  reconstruction).

Crop (the region of interest, decided before any metric): a reconstructed point is dropped when
it lies outside the target's bounding box grown by tau on every side, or when it is ground: below
z = tau and farther than tau from the target. What was dropped is counted in metrics.json.

The steps: the inputs (:func:`read_inputs`: plan, scene, reconstruction summary; their hash,
:func:`input_hash_of`, against metrics.json's to skip a current evaluation), the data (meshes,
tau, flight record, points, sparse model), the surface samples, the point metrics, the patch
metrics, the camera metrics, then patches.csv, report.html and the record (:func:`write_metrics`,
metrics.json, last).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from vpsim.core import artifacts
from vpsim.core.camera import Intrinsics, camera_centre
from vpsim.core.errors import InputError
from vpsim.core.records import CapturesRecord, MetricsRecord, PlanRecord, ReconSummary, SceneRecord
from vpsim.core.timing import StepTimes
from vpsim.eval.metrics import (
    DENSE_SAMPLES,
    SurfaceIndex,
    capture_geometry,
    confusion,
    crop,
    distances,
    distances_in_box,
    image_inspection,
    inspection_chain,
    observing_image_counts,
    pose_errors,
    precision_curve,
    precision_recall_f,
    realised_shares,
    surface_samples,
)
from vpsim.fly.patch_pixels import read_patch_pixels
from vpsim.plan.cover import CoverProblem
from vpsim.plan.gsd import focal_px
from vpsim.plan.pairs import PairRule
from vpsim.plan.visibility import Constraints, PatchArrays, VisibilityModel, visibility_matrix
from vpsim.recon.model import SparseModel, load_sparse_model, read_points_ply
from vpsim.scene.exterior import ground_faces

log = logging.getLogger(__name__)

EVAL_ALGORITHM_VERSION = 2
TAU_FRACTION = 0.005  # default tau: 0.5 % of the target's bounding-box diagonal
CURVE_FRACTIONS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02)
REALISED_SHARE = 0.5  # a patch is realised when this share of its surface is reconstructed
MIN_PIXELS = 9  # an image shows a patch with at least this many of its pixels (3 x 3) ...
MIN_SHARE = 0.5  # ... making at least this share of its projected area (the rest occluded)
SURFACE_SAMPLES = 200_000
MAX_POINTS = 400_000  # larger clouds are subsampled (seeded) before any metric
PATCH_COLUMNS = ["patch_id", "centroid_x", "centroid_y", "centroid_z", "area_m2",
                 "claimed_views", "claimed", "n_samples", "realised_share", "realised",
                 "observing_images", "flown_claimed_views", "flown_claimed", "image_views",
                 "inspected_views", "inspected"]


# -- the steps' results ---------------------------------------------------------------------

@dataclass(frozen=True)
class EvalInputs:
    """The evaluation's inputs, resolved and checked, and their hash."""

    plan_path: Path
    recon_dir: Path
    out_dir: Path
    plan: PlanRecord
    gamma: int
    counts: np.ndarray  # (P,) int, the selected viewpoints seeing each patch (the claim)
    mesh_path: Path  # the target mesh
    patches_path: Path  # patches.ply
    summary: ReconSummary  # the reconstruction's summary.json
    flight_dir: Path | None  # the flight summary.json names, None when it names none
    captures_path: Path | None
    points_path: Path  # points.ply, else sparse.ply
    metrics_path: Path


@dataclass(frozen=True)
class _Data:
    """What is evaluated, loaded: meshes, tau, the flight record, the reconstruction."""

    target: trimesh.Trimesh
    patches: trimesh.Trimesh  # P faces
    bounds: np.ndarray  # (2, 3) m, the target's bounding box
    diagonal: float  # m, of the bounding box
    tau: float  # m
    tau_given: bool  # False: TAU_FRACTION of the diagonal
    captures: CapturesRecord | None
    route: dict | None  # route.json
    points: np.ndarray  # (N, 3) m, the reconstructed points as loaded
    model: SparseModel | None  # None when there is none
    failure: str | None  # why the reconstruction failed, as recorded or found on loading


@dataclass(frozen=True)
class _Surface:
    """Surface samples of the target (ground-contact faces excluded), their patches, and the
    nearest-surface indexes of the target and the patches."""

    ground: np.ndarray  # (F,) bool, target faces not sampled
    points: np.ndarray  # (S, 3) m
    patch: np.ndarray  # (S,) int, the patch of each sample
    area: float  # m², of the faces sampled
    seed: int
    target_index: SurfaceIndex
    patch_index: SurfaceIndex

    @property
    def spacing(self) -> float:
        """Mean distance between samples (m)."""
        return float(np.sqrt(self.area / max(len(self.points), 1)))


@dataclass(frozen=True)
class _Points:
    """The reconstructed points (N used, K kept) against the target."""

    n_loaded: int
    outside: np.ndarray  # (N,) bool, cropped: outside the bounding box grown by tau
    on_ground: np.ndarray  # (N,) bool, cropped: ground
    kept: np.ndarray  # (N,) bool
    accuracy: np.ndarray  # (K,) m, each kept point's distance to the target
    completeness: np.ndarray  # (S,) m, each surface sample's distance to a kept point
    kept_points: np.ndarray  # (K, 3) m


@dataclass(frozen=True)
class _Patches:
    """Per patch: realised share against the claim."""

    centroids: np.ndarray  # (P, 3) m
    share: np.ndarray  # (P,) realised share in [0, 1]
    n_samples: np.ndarray  # (P,) surface samples on the patch
    claimed: np.ndarray  # (P,) bool
    realised: np.ndarray  # (P,) bool
    table: dict  # confusion() of claimed against realised


@dataclass(frozen=True)
class _Inspection:
    """Per patch: the claim over the flown viewpoints and what the images showed (None: not
    measured, ``note`` says why); the chain of :func:`inspection_chain`."""

    flown_views: np.ndarray | None  # (P,) requirement counts of the captured views, true poses
    flown: np.ndarray | None  # (P,) bool, flown_views >= gamma
    image_views: np.ndarray | None  # (P,) images showing the patch
    inspected_views: np.ndarray | None  # (P,) images inspecting it
    inspected: np.ndarray | None  # (P,) bool, inspected_views >= gamma
    gsd_limit_mm: float | None  # the GSD an image must reach
    chain: dict
    note: str | None


@dataclass(frozen=True)
class _Cameras:
    """The sparse model against the flight: observing images, registration, pose errors."""

    observing: np.ndarray | None  # (P,) int, None without a sparse model
    n_sparse: int  # sparse points
    images: list[dict]  # one record per image
    position_error: np.ndarray  # (M,) m, of the M registered images with a true pose
    rotation_error: np.ndarray  # (M,) deg
    n_images: int
    registered: int


@dataclass(frozen=True)
class _Results:
    """Every step's result: what the record and the report are made of."""

    inputs: EvalInputs
    data: _Data
    surface: _Surface
    points: _Points
    patches: _Patches
    cameras: _Cameras
    inspection: _Inspection
    failure: str | None  # the reconstruction's, or no point near the target


# -- the stage ------------------------------------------------------------------------------

def run_evaluation(plan_path: Path, recon_dir: Path, out_dir: Path, tau_m: float | None = None,
                   *, samples: int = SURFACE_SAMPLES, seed: int = 0) -> Path:
    """Evaluate the reconstruction in ``recon_dir`` against the plan at ``plan_path``; write
    metrics.json, patches.csv and report.html into ``out_dir``; return metrics.json's path.

    ``tau_m`` defaults to 0.5 % of the target's bounding-box diagonal. Skipped when metrics.json
    exists for the same inputs and settings.
    """
    times = StepTimes()
    inputs = read_inputs(plan_path, recon_dir, out_dir)
    input_hash = input_hash_of(inputs, {"tau_m": tau_m, "samples": samples, "seed": seed})
    if MetricsRecord.current(inputs.metrics_path, input_hash, "evaluation") is not None:
        return inputs.metrics_path
    with times.step("load"):
        data = _load(inputs, tau_m)
    with times.step("samples"):
        surface = _sample_surface(data, samples, seed)
    with times.step("points"):
        points = _point_metrics(data, surface, seed)
    failure = _failure(data, points)
    if failure:
        points = dataclasses.replace(
            points, accuracy=np.zeros(0), completeness=np.full(len(surface.points), np.inf),
            kept_points=np.zeros((0, 3)))
    with times.step("patches"):
        patches = _patch_metrics(inputs, data, surface, points)
    with times.step("sparse"):
        cameras = _camera_metrics(inputs, data, surface, failure)
    with times.step("inspection"):
        inspection = _inspection(inputs, data, patches)
    results = _Results(inputs, data, surface, points, patches, cameras, inspection, failure)
    metrics = _metrics_record(results, input_hash)
    if surface.spacing > data.tau / 2:
        log.warning("surface samples %.3g m apart on average, coarse for tau = %.3g m",
                    surface.spacing, data.tau)
    with times.step("report"):
        _write_patches_and_report(results, metrics)
    times.total()
    metrics.timings_s = {k: round(v, 3) for k, v in times.wall_s.items()}
    metrics.cpu_s = {k: round(v, 3) for k, v in times.cpu_s.items()}
    write_metrics(inputs, metrics)
    log.info("evaluation: claimed %.1f %%, realised %.1f %%, completeness %.1f %%; %.1f s",
             100 * metrics.claimed_coverage, 100 * metrics.realised_coverage,
             100 * metrics.completeness, times.wall_s["total"])
    return inputs.metrics_path


# -- inputs -----------------------------------------------------------------------------------

def read_inputs(plan_path: Path, recon_dir: Path, out_dir: Path) -> EvalInputs:
    """Resolve and check the evaluation's inputs: the plan (a plan.json or a folder holding
    one), the scene record beside it, the reconstruction folder's summary.json, and the paths
    of the points, the flight record and metrics.json. Bad input raises InputError."""
    plan_path = PlanRecord.locate(plan_path)
    recon_dir, out_dir = Path(recon_dir), Path(out_dir)
    plan, gamma, counts, mesh_path, patches_path, scene_path = _read_plan(plan_path)
    if scene_path.is_file():  # the meshes read later are as the scene stage wrote them
        SceneRecord.read(scene_path).check_outputs()
    summary = _read_summary(recon_dir)
    flight_dir = recon_dir / summary.flight if summary.flight else None
    points_path = recon_dir / "points.ply"
    if not points_path.is_file() and (recon_dir / "sparse.ply").is_file():
        points_path = recon_dir / "sparse.ply"
    return EvalInputs(plan_path, recon_dir, out_dir, plan, gamma, counts, mesh_path,
                      patches_path, summary, flight_dir,
                      flight_dir / CapturesRecord.FILE if flight_dir else None, points_path,
                      out_dir / MetricsRecord.FILE)


def _read_plan(plan_path: Path) -> tuple[PlanRecord, int, np.ndarray, Path, Path, Path]:
    """plan.json, its gamma, patch counts (P,) and the paths of the target mesh, patches.ply
    and the scene record it names."""
    plan = PlanRecord.read(plan_path, missing="no plan.json (run the plan stage first)")
    scene = plan.scene
    if None in (plan.gamma, plan.patch_counts, scene.mesh, scene.patches):
        raise InputError("plan.json lacks gamma, patch_counts or scene paths", plan_path)
    return (plan, plan.gamma, np.asarray(plan.patch_counts, dtype=np.int64),
            plan_path.parent / scene.mesh, plan_path.parent / scene.patches,
            plan_path.parent / (SceneRecord.FILE if scene.scene_json is None
                                else scene.scene_json))


def _read_summary(recon_dir: Path) -> ReconSummary:
    """The reconstruction's summary.json, its outputs checked."""
    if not recon_dir.is_dir():
        raise InputError("no reconstruction folder", recon_dir)
    summary = ReconSummary.read(recon_dir / ReconSummary.FILE,
                                missing="no summary.json (run the reconstruct stage first)")
    summary.check_outputs()
    return summary


def input_hash_of(inputs: EvalInputs, settings: dict) -> str:
    """The hash of the input files (plan, meshes, summary, points, flight record, sparse model)
    and the evaluation's ``settings``: metrics.json is current when it records the same."""
    sparse = inputs.recon_dir / "sparse"
    sparse_files = sorted(sparse.rglob("*.bin")) if sparse.is_dir() else []
    return artifacts.settings_hash(
        inputs.plan_path, inputs.mesh_path, inputs.patches_path, inputs.summary.path,
        inputs.points_path, inputs.captures_path,
        *sparse_files, settings, EVAL_ALGORITHM_VERSION)


def _load(inputs: EvalInputs, tau_m: float | None) -> _Data:
    """Load the meshes, the flight record and the reconstruction; resolve tau (m)."""
    target = _load_mesh(inputs.mesh_path, "target")
    patches = _load_mesh(inputs.patches_path, "patches")
    if len(inputs.counts) != len(patches.faces):
        raise InputError(f"patch_counts has {len(inputs.counts)} entries but patches.ply has "
                         f"{len(patches.faces)} faces", inputs.plan_path)
    bounds = np.array([target.vertices.min(axis=0), target.vertices.max(axis=0)])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    tau = float(tau_m) if tau_m is not None else TAU_FRACTION * diagonal
    if not (np.isfinite(tau) and tau > 0):
        raise InputError(f"tau must be a positive number of metres, not {tau_m}")
    captures = _read_captures(inputs.captures_path)
    route = _read_route(inputs.flight_dir, captures) if captures is not None else None
    points, failure = _read_points(inputs.points_path, inputs.summary.failure or None)
    model = (load_sparse_model(inputs.recon_dir)
             if not failure or (inputs.recon_dir / "sparse").is_dir() else None)
    return _Data(target, patches, bounds, diagonal, tau, tau_m is not None, captures, route,
                 points, model, failure)


def _load_mesh(path: Path, what: str) -> trimesh.Trimesh:
    if not path.is_file():
        raise InputError(f"the plan's {what} mesh is missing", path)
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:
        raise InputError(f"cannot read the {what} mesh ({exc})", path) from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"the {what} mesh has no faces", path)
    return mesh


def _read_captures(captures_path: Path | None) -> CapturesRecord | None:
    """The flight record, its outputs checked; None (with a warning) when there is none."""
    if captures_path is not None and captures_path.is_file():
        captures = CapturesRecord.read(captures_path)
        captures.check_outputs(missing_ok=True)
        return captures
    if captures_path is not None:
        log.warning("no flight record at %s: pose errors and capture failures are not reported",
                    captures_path)
    return None


def _read_route(flight_dir: Path, captures: CapturesRecord) -> dict | None:
    """The flight's route.json (for the report), None when it is missing or unreadable."""
    route_path = flight_dir / (captures.route or "route.json")
    if not route_path.is_file():
        return None
    try:
        return json.loads(route_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        log.warning("unreadable route: %s", route_path)
        return None


def _read_points(points_path: Path, failure: str | None) -> tuple[np.ndarray, str | None]:
    """The reconstructed points (N, 3) (none after a ``failure``) and the failure, which an
    empty or missing points file becomes."""
    if failure:
        return np.zeros((0, 3)), failure
    if not points_path.is_file():
        return np.zeros((0, 3)), "the reconstruction has no points (no points.ply)"
    points = read_points_ply(points_path)[0]
    if len(points) == 0:
        return points, f"the reconstruction has no points ({points_path.name} is empty)"
    return points, None


# -- metrics ----------------------------------------------------------------------------------

def _sample_surface(data: _Data, samples: int, seed: int) -> _Surface:
    """``samples`` surface samples of the target, assigned to their nearest patch."""
    ground = ground_faces(data.target, data.diagonal)
    points, _ = surface_samples(data.target, ground, samples, seed)
    patch_index = SurfaceIndex(data.patches, dense=min(DENSE_SAMPLES, 50 * len(data.patches.faces)),
                               seed=seed)
    _, patch = patch_index.query(points)
    target_index = SurfaceIndex(data.target, seed=seed)
    return _Surface(ground, points, patch, float(data.target.area_faces[~ground].sum()), seed,
                    target_index, patch_index)


def _point_metrics(data: _Data, surface: _Surface, seed: int) -> _Points:
    """Subsample (seeded) to MAX_POINTS, crop, then accuracy and completeness."""
    points = data.points
    n_loaded = len(points)
    if n_loaded > MAX_POINTS:
        rng = np.random.default_rng(seed)
        points = points[np.sort(rng.choice(n_loaded, MAX_POINTS, replace=False))]
    dist = distances_in_box(surface.target_index, points, data.bounds, data.tau)
    outside, on_ground = crop(points, data.bounds, data.tau, dist)
    kept = ~outside & ~on_ground
    kept_points = points[kept]
    return _Points(n_loaded, outside, on_ground, kept, dist[kept],
                   distances(surface.points, kept_points), kept_points)


def _failure(data: _Data, points: _Points) -> str | None:
    """The reconstruction's failure, or none of its points near the target."""
    if not data.failure and len(points.kept_points) == 0:
        return (f"no reconstructed point lies near the target ({len(points.kept)} points, "
                "all cropped out)")
    return data.failure


def _patch_metrics(inputs: EvalInputs, data: _Data, surface: _Surface,
                   points: _Points) -> _Patches:
    """Each patch's realised share against the plan's claim."""
    centroids = np.asarray(data.patches.triangles).mean(axis=1)
    share, n_samples = realised_shares(surface.patch, points.completeness, data.tau, centroids,
                                       points.kept_points)
    claimed = inputs.counts >= inputs.gamma
    realised = share >= REALISED_SHARE
    return _Patches(centroids, share, n_samples, claimed, realised, confusion(claimed, realised))


def _camera_metrics(inputs: EvalInputs, data: _Data, surface: _Surface,
                    failure: str | None) -> _Cameras:
    """Observing images per patch, registration and pose errors from the sparse model."""
    model, summary = data.model, inputs.summary
    n_patches = len(data.patches.faces)
    observing = None
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    n_sparse = 0
    if model is not None:
        poses = {_image_key(name): pose for name, pose in model.poses.items()}
        n_sparse = len(model.points)
        if not failure and n_sparse:
            sparse_dist = distances_in_box(surface.target_index, model.points, data.bounds,
                                           data.tau)
            _, point_patch = surface.patch_index.query(model.points)
            observing = observing_image_counts(point_patch, sparse_dist <= data.tau,
                                               model.track_point, model.track_image, n_patches)
        else:
            observing = np.zeros(n_patches, dtype=np.int64)
    images, pose_pos, pose_rot = _image_records(summary, data.captures, poses)
    n_images = int(summary.n_images or len(images))
    registered = int(sum(1 for im in images if im["registered"])) if images else \
        summary.registered
    if failure and model is None:
        registered = summary.registered
    return _Cameras(observing, n_sparse, images, pose_pos, pose_rot, n_images, registered)


def _image_key(name: str) -> str:
    """An image's file name: how the flight record, the summary and the model are matched."""
    return Path(str(name)).name


def _image_records(summary: ReconSummary, captures: CapturesRecord | None,
                   model: dict[str, tuple[np.ndarray, np.ndarray]]
                   ) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """One record per image: name, viewpoint, registered, pose errors against the true pose;
    and the position (M,) m and rotation (M,) deg errors of the images that have both.
    ``model``: {image file name: cam_from_world (R (3, 3), t (3,))} of the posed images."""
    registered_names = {_image_key(n) for n in summary.registered_names}
    registered = set(model) if model else registered_names
    records: list[dict] = []
    seen = set()
    pos, rot = [], []
    for capture in captures.captures if captures is not None else []:
        key = _image_key(capture.image)
        seen.add(key)
        record = {"image": capture.image, "viewpoint_id": capture.viewpoint_id,
                  "registered": key in registered, "position_error_m": None,
                  "rotation_error_deg": None}
        actual = (capture.actual or {}).get("cam_from_world")
        if key in model and actual:
            r_est, t_est = model[key]
            p, a = pose_errors(r_est[None], t_est[None], np.asarray(actual["R"], float)[None],
                               np.asarray(actual["t"], float)[None])
            record["position_error_m"], record["rotation_error_deg"] = float(p[0]), float(a[0])
            pos.append(p[0])
            rot.append(a[0])
        records.append(record)
    others = [*summary.registered_names, *summary.unregistered_names, *summary.missing_images]
    for name in others:
        key = _image_key(name)
        if key not in seen:
            seen.add(key)
            records.append({"image": name, "viewpoint_id": None, "registered": key in registered,
                            "position_error_m": None, "rotation_error_deg": None})
    return records, np.asarray(pos, float), np.asarray(rot, float)


# -- the inspection chain ---------------------------------------------------------------------

def _inspection(inputs: EvalInputs, data: _Data, patches: _Patches) -> _Inspection:
    """The claim over the flown viewpoints and the images' inspection, per patch, and the
    chain from the claim to the reconstruction."""
    plan, captures, gamma = inputs.plan, data.captures, inputs.gamma
    note = None
    poses = _true_poses(captures)
    if poses is None or plan.camera is None or plan.constraints is None:
        note = ("no flight record with true poses" if poses is None else
                "plan.json has no camera or constraints")
        return _Inspection(None, None, None, None, None, None,
                           inspection_chain(patches.claimed, None, None, patches.realised), note)
    rotations, translations = poses
    flown_views = _flown_claim(plan, data, rotations, translations, gamma)
    flown = flown_views >= gamma
    image_views = inspected_views = inspected = limit = None
    if all(c.patches for c in captures.captures) and captures.camera is not None:
        image_views, inspected_views, limit = _image_inspection(
            inputs, data, captures, rotations, translations)
        inspected = inspected_views >= gamma
    else:
        note = "the flight did not record the patches its images show (flown before FLY 2)"
    chain = inspection_chain(patches.claimed, flown, inspected, patches.realised)
    return _Inspection(flown_views, flown, image_views, inspected_views, inspected, limit,
                       chain, note)


def _true_poses(captures: CapturesRecord | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The true ``cam_from_world`` of every capture, R (C, 3, 3) and t (C, 3); None without a
    flight record or when a capture lacks its true pose."""
    if captures is None:
        return None
    poses = [(c.actual or {}).get("cam_from_world") for c in captures.captures]
    if not all(poses):
        return None
    rotations = np.array([pose["R"] for pose in poses], dtype=np.float64).reshape(-1, 3, 3)
    translations = np.array([pose["t"] for pose in poses], dtype=np.float64).reshape(-1, 3)
    return rotations, translations


def _intrinsics(camera: dict) -> Intrinsics:
    """The pinhole camera of a record's "camera" block."""
    return Intrinsics(*(camera[k] for k in ("width", "height", "fx", "fy", "cx", "cy")))


def _constraints(plan: PlanRecord) -> Constraints:
    """The planner's sensor constraints as plan.json records them."""
    c = plan.constraints
    return Constraints(float(c["fod_min_m"]), float(c["fod_max_m"]),
                       float(np.radians(c["max_incidence_deg"])))


def _flown_claim(plan: PlanRecord, data: _Data, rotations: np.ndarray,
                 translations: np.ndarray, gamma: int) -> np.ndarray:
    """Per patch (P,): the plan's requirement count over the captured views at their true
    poses (R (C, 3, 3), t (C, 3)), by the planner's visibility model and its rule (views, or
    paired views when the plan asked for triangulation pairs). Zero roll about the true
    optical axis: the gimbal holds the roll at zero."""
    corners = np.asarray(data.patches.triangles, dtype=np.float64)
    patch_arrays = PatchArrays.from_corners(corners)
    if len(rotations) == 0:
        return np.zeros(len(corners), dtype=np.int64)
    model = VisibilityModel(data.target, patch_arrays, _intrinsics(plan.camera),
                            _constraints(plan))
    positions = camera_centre(rotations, translations)
    csr = visibility_matrix(positions, rotations[:, 2], patch_arrays, model.intrinsics,
                            model.constraints, model.occluder)
    requirement = plan.requirement or {}
    angle = requirement.get("triangulation_angle_deg")
    rule = (PairRule.from_geometry(csr, positions, patch_arrays.centroids, tuple(angle))
            if requirement.get("kind") == "triangulation" and angle else None)
    return CoverProblem(csr, gamma, rule).counts(np.arange(len(positions)))


def _image_inspection(inputs: EvalInputs, data: _Data, captures: CapturesRecord,
                      rotations: np.ndarray, translations: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Per patch: the images showing it (P,) and inspecting it (P,), and the GSD limit
    (mm/px): the plan's asked GSD, else the GSD at FOD max, with the images' focal length."""
    corners = np.asarray(data.patches.triangles, dtype=np.float64)
    intrinsics = _intrinsics(captures.camera)
    focal = focal_px(intrinsics)
    constraints = _constraints(inputs.plan)
    asked = inputs.plan.constraints.get("gsd_mm")
    limit = float(asked) if asked is not None else constraints.fod_max_m * 1000.0 / focal
    c, n = len(captures.captures), len(corners)
    pixels, area, distance, cos_incidence = (np.zeros((c, n)) for _ in range(4))
    for i, capture in enumerate(captures.captures):
        pixels[i] = read_patch_pixels(inputs.flight_dir / capture.patches, n)
        area[i], distance[i], cos_incidence[i] = capture_geometry(
            corners, rotations[i], translations[i], intrinsics)
    shown, inspected = image_inspection(pixels, area, distance * 1000.0 / focal, cos_incidence,
                                        limit, float(np.cos(constraints.max_incidence_rad)),
                                        MIN_PIXELS, MIN_SHARE)
    return shown, inspected, limit


# -- the record and the files -----------------------------------------------------------------

def _metrics_record(r: _Results, input_hash: str) -> MetricsRecord:
    """metrics.json (without its "outputs")."""
    inputs, data, points, patches, cameras = r.inputs, r.data, r.points, r.patches, r.cameras
    plan, summary, captures = inputs.plan, inputs.summary, data.captures
    acc, tau, n_patches = points.accuracy, data.tau, len(patches.claimed)
    precision, completeness, f = precision_recall_f(acc, points.completeness, tau)
    curve_taus = sorted({round(fr * data.diagonal, 12) for fr in CURVE_FRACTIONS} | {tau})
    table = patches.table
    return MetricsRecord(
        input_hash=input_hash,
        plan=artifacts.relative_path(inputs.plan_path, inputs.out_dir),
        recon=artifacts.relative_path(inputs.recon_dir, inputs.out_dir),
        flight=artifacts.relative_path(inputs.flight_dir, inputs.out_dir)
        if inputs.flight_dir is not None and captures is not None else None,
        scene=plan.scene.name,
        surface=plan.scene.surface,
        method=plan.method,
        gamma=inputs.gamma,
        n_patches=n_patches,
        failure=r.failure,
        claimed_coverage=float(patches.claimed.mean()) if n_patches else 0.0,
        plan_coverage=plan.coverage,
        flown_claimed_coverage=_share(r.inspection.flown),
        inspected_coverage=_share(r.inspection.inspected),
        inspection=_inspection_record(r),
        realised_coverage=float(patches.realised.mean()) if n_patches else 0.0,
        realised_share_threshold=REALISED_SHARE,
        n_images=cameras.n_images,
        registered_images=cameras.registered,
        tau_m=tau,
        tau_definition="given" if data.tau_given else
        f"{TAU_FRACTION * 100:g} % of the target's bounding-box diagonal",
        diagonal_m=data.diagonal,
        accuracy_m={**artifacts.summary_stats(acc),
                    "mean": float(acc.mean()) if len(acc) else None},
        precision=precision,
        completeness=completeness,
        f_score=f,
        patches={k: table[k] for k in ("claimed", "realised", "claimed_not_realised",
                                       "realised_not_claimed")},
        patch_table=table,
        claimed_not_realised_ids=np.flatnonzero(patches.claimed & ~patches.realised).tolist(),
        curve=precision_curve(acc, points.completeness, curve_taus),
        pose_error={"n": len(cameras.position_error),
                    "position_m": artifacts.summary_stats(cameras.position_error),
                    "rotation_deg": artifacts.summary_stats(cameras.rotation_error)},
        images=cameras.images,
        points=_points_record(r),
        surface_samples=_samples_record(r),
        distance_method="exact point-triangle distance over candidate triangles (the 4 "
                        "nearest dense-sample triangles and the 1-ring of the nearest)",
        observing_images_definition="distinct registered images with a track element of an "
                                    "SfM point within tau of the target whose nearest patch "
                                    "is this one" if cameras.observing is not None else None,
        reconstruction={k: getattr(summary, k) for k in (
            "n_points", "mean_reprojection_error_px", "alignment", "dense", "timings_s")},
        flight_summary={"missed": captures.missed if captures is not None else [],
                        "skipped": captures.skipped if captures is not None else []},
    )


def _share(flags: np.ndarray | None) -> float | None:
    """The share of True in ``flags`` (P,) bool; None when not measured."""
    return None if flags is None else float(flags.mean()) if len(flags) else 0.0


def _inspection_record(r: _Results) -> dict[str, Any]:
    """metrics.json's "inspection": the chain, what each link lost, and the definitions."""
    ins = r.inspection
    constraints = r.inputs.plan.constraints or {}
    return {
        "headline": "inspection" if r.inputs.gamma == 1 else "reconstruction",
        "chain": {k: ins.chain[k] for k in ("claimed", "flown", "inspected", "realised")},
        "lost": ins.chain["lost"],
        "lost_ids": ins.chain["lost_ids"],
        "gsd_limit_mm": ins.gsd_limit_mm,
        "gsd_limit": "the plan's asked GSD" if constraints.get("gsd_mm") is not None
        else "the GSD at the plan's FOD max",
        "max_incidence_deg": constraints.get("max_incidence_deg"),
        "min_pixels": MIN_PIXELS,
        "min_share": MIN_SHARE,
        "flown_definition": "the plan's requirement counts over the captured viewpoints at "
                            "their true poses, the planner's visibility model",
        "inspected_definition": "shown in >= gamma captured images (>= min_pixels pixels of "
                                "the patch, unoccluded in the renderer's segmentation and "
                                "depth, and >= min_share of its projected area) at a GSD "
                                "<= gsd_limit_mm and an incidence <= max_incidence_deg",
        "note": ins.note,
    }


def _points_record(r: _Results) -> dict[str, Any]:
    """metrics.json's "points": how many were loaded, used, cropped and kept."""
    points = r.points
    return {
        "file": r.inputs.points_path.name if r.inputs.points_path.is_file() else None,
        "loaded": points.n_loaded,
        "used": len(points.kept),
        "subsampled_to": MAX_POINTS if points.n_loaded > MAX_POINTS else None,
        "cropped_outside_bbox": int(points.outside.sum()),
        "cropped_ground": int(points.on_ground.sum()),
        "kept": int(points.kept.sum()),
        "crop": "dropped: outside the target's bounding box grown by tau, or below "
                "z = tau and farther than tau from the target (ground)",
        "sparse_points": r.cameras.n_sparse,
    }


def _samples_record(r: _Results) -> dict[str, Any]:
    """metrics.json's "surface_samples": how completeness was sampled."""
    surface = r.surface
    return {
        "count": len(surface.points),
        "seed": surface.seed,
        "area_m2": surface.area,
        "mean_spacing_m": surface.spacing,
        "ground_faces_excluded": int(surface.ground.sum()),
        "patch_assignment": "nearest point on patches.ply",
        "patches_without_samples": int(np.count_nonzero(r.patches.n_samples == 0)),
    }


def _write_patches_and_report(r: _Results, metrics: MetricsRecord) -> None:
    """Write patches.csv and report.html beside metrics.json."""
    from vpsim.eval.report import ReportData, write_report

    inputs, data, patches, cameras = r.inputs, r.data, r.patches, r.cameras
    rows = _patch_rows(data.patches, inputs.counts, patches, cameras.observing, r.inspection)
    artifacts.write_bytes(inputs.out_dir / "patches.csv", _csv_bytes(rows))
    report = ReportData(
        metrics=metrics, patch_corners=np.asarray(data.patches.triangles),
        claimed_views=inputs.counts, realised_share=patches.share, claimed=patches.claimed,
        realised=patches.realised, observing=cameras.observing, accuracy=r.points.accuracy,
        pose_position_m=cameras.position_error, pose_rotation_deg=cameras.rotation_error,
        viewpoints=[vp.to_json() for vp in inputs.plan.viewpoints],
        view_graph=inputs.plan.view_graph, route=data.route, flight_dir=inputs.flight_dir,
        captures=data.captures, rows=rows, plan_gsd=inputs.plan.gsd)
    write_report(inputs.out_dir / "report.html", report)


def write_metrics(inputs: EvalInputs, metrics: MetricsRecord) -> Path:
    """Write metrics.json (last: it names the digests of patches.csv and report.html)."""
    out_dir = inputs.out_dir
    metrics.outputs = artifacts.output_digests(out_dir, [out_dir / "patches.csv",
                                                         out_dir / "report.html"])
    return metrics.write(inputs.metrics_path)


def _patch_rows(mesh: trimesh.Trimesh, counts: np.ndarray, patches: _Patches,
                observing: np.ndarray | None, inspection: _Inspection) -> list[dict]:
    """patches.csv's rows (PATCH_COLUMNS), one per patch of ``mesh`` (None: not measured)."""
    area = np.asarray(mesh.area_faces)
    centroids = patches.centroids
    measured = {"observing_images": observing, "flown_claimed_views": inspection.flown_views,
                "flown_claimed": inspection.flown, "image_views": inspection.image_views,
                "inspected_views": inspection.inspected_views,
                "inspected": inspection.inspected}
    return [{"patch_id": i, "centroid_x": centroids[i, 0], "centroid_y": centroids[i, 1],
             "centroid_z": centroids[i, 2], "area_m2": area[i], "claimed_views": int(counts[i]),
             "claimed": bool(patches.claimed[i]), "n_samples": int(patches.n_samples[i]),
             "realised_share": float(patches.share[i]), "realised": bool(patches.realised[i]),
             **{k: None if v is None else v[i].item() for k, v in measured.items()}}
            for i in range(len(counts))]


def _csv_bytes(rows: list[dict]) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(PATCH_COLUMNS)
    for row in rows:
        out = []
        for key in PATCH_COLUMNS:
            value = row[key]
            if value is None:
                out.append("")
            elif isinstance(value, bool):
                out.append(str(int(value)))
            elif isinstance(value, float):
                out.append(f"{value:.6g}")
            else:
                out.append(str(value))
        writer.writerow(out)
    return buffer.getvalue().encode("utf-8")

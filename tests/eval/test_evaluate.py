"""The evaluate stage: metric functions on synthetic data, run_evaluation on a box scene."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vpsim.core.errors import InputError
from vpsim.core.records import MetricsRecord
from vpsim.core.settings import SceneSettings
from vpsim.eval.metrics import (
    SurfaceIndex,
    crop,
    distances,
    f_score,
    observing_image_counts,
    patch_shares,
    pose_errors,
    precision_recall_f,
    surface_samples,
)
from vpsim.eval.stage import PATCH_COLUMNS, run_evaluation
from vpsim.scene.stage import build_scene, load_scene

SAMPLES = 20_000


def grid_square(n: int = 4, z: float = 1.0) -> trimesh.Trimesh:
    """The unit square [0, 1]^2 at height z, facing up, as 2 n^2 triangles."""
    xs = np.linspace(0.0, 1.0, n + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b = i * (n + 1) + j, (i + 1) * (n + 1) + j
            faces += [[a, b, b + 1], [a, b + 1, a + 1]]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


# -- pure functions -------------------------------------------------------------------------

def test_surface_samples_are_uniform_on_the_kept_faces() -> None:
    square = grid_square(2)
    exclude = np.zeros(len(square.faces), bool)
    exclude[:4] = True  # faces 0-3: the x < 0.5 half
    points, face = surface_samples(square, exclude, 10_000, seed=3)
    assert points.shape == (10_000, 3) and face.shape == (10_000,)
    assert np.all(face >= 4)
    assert points[:, 0].min() >= 0.5 - 1e-12
    assert np.allclose(points[:, 2], 1.0)
    assert abs(np.mean(points[:, 1] < 0.5) - 0.5) < 0.03
    again, _ = surface_samples(square, exclude, 10_000, seed=3)
    assert np.array_equal(points, again)


def test_points_on_the_surface_give_precision_and_completeness_one() -> None:
    square = grid_square()
    samples, _ = surface_samples(square, np.zeros(len(square.faces), bool), 5000, seed=0)
    points, _ = surface_samples(square, np.zeros(len(square.faces), bool), 50_000, seed=1)
    tau = 0.02
    acc = SurfaceIndex(square).query(points)[0]
    comp = distances(samples, points)
    assert acc.max() < 1e-9
    p, r, f = precision_recall_f(acc, comp, tau)
    assert (p, r, f) == (1.0, 1.0, 1.0)


def test_half_the_surface_missing_halves_completeness_and_unrealises_those_patches() -> None:
    square = grid_square(4)
    samples, _ = surface_samples(square, np.zeros(len(square.faces), bool), 20_000, seed=0)
    points, _ = surface_samples(square, np.zeros(len(square.faces), bool), 50_000, seed=1)
    points = points[points[:, 0] < 0.5]
    tau = 0.01
    comp = distances(samples, points)
    p, r, _ = precision_recall_f(SurfaceIndex(square).query(points)[0], comp, tau)
    assert p == 1.0
    assert abs(r - 0.5) < 0.02
    _, patch = SurfaceIndex(square).query(samples)
    share, n = patch_shares(patch, comp, tau, len(square.faces))
    assert n.sum() == len(samples) and np.all(n > 0)
    centroid_x = square.triangles.mean(axis=1)[:, 0]
    assert np.all(share[centroid_x < 0.5] > 0.95)
    assert np.all(share[centroid_x > 0.5] < 0.1)  # a tau-wide band along x = 0.5 at most


def test_points_two_tau_off_the_surface_give_precision_zero() -> None:
    square = grid_square()
    tau = 0.01
    points, _ = surface_samples(square, np.zeros(len(square.faces), bool), 20_000, seed=1)
    points = points + [0.0, 0.0, 2 * tau]
    acc = SurfaceIndex(square).query(points)[0]
    assert np.allclose(acc, 2 * tau)
    samples, _ = surface_samples(square, np.zeros(len(square.faces), bool), 2000, seed=0)
    p, r, f = precision_recall_f(acc, distances(samples, points), tau)
    assert (p, r, f) == (0.0, 0.0, 0.0)


def test_f_score_formula() -> None:
    assert f_score(0.5, 1.0) == pytest.approx(2 / 3)
    assert f_score(0.8, 0.6) == pytest.approx(2 * 0.8 * 0.6 / 1.4)
    assert f_score(0.0, 0.0) == 0.0
    p, r, f = precision_recall_f(np.array([0.0, 0.0, 1.0, 1.0]), np.array([0.0, 1.0]), 0.5)
    assert (p, r) == (0.5, 0.5) and f == pytest.approx(0.5)
    assert precision_recall_f(np.zeros(0), np.zeros(3), 0.1) == (0.0, 1.0, 0.0)


def test_surface_distance_agrees_with_trimesh_exact() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=2)
    box = trimesh.creation.box([1.0, 2.0, 0.5])
    box.apply_translation([2.0, 0.0, 0.0])
    mesh = trimesh.util.concatenate([mesh, box])
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.5, 3.5, (3000, 3))
    near, _ = trimesh.sample.sample_surface(mesh, 3000, seed=0)
    points = np.vstack([points, near + rng.normal(0, 0.02, near.shape)])
    _, exact, _ = trimesh.proximity.closest_point(mesh, points)
    ours = SurfaceIndex(mesh).query(points)[0]
    assert np.all(ours >= exact - 1e-9)  # an upper bound by construction
    assert np.percentile(ours - exact, 99) < 1e-6
    assert np.max(ours - exact) < 0.01


def test_distances_to_nothing_are_infinite() -> None:
    assert np.all(np.isinf(distances(np.zeros((3, 3)), np.zeros((0, 3)))))


def test_crop_drops_far_points_and_ground() -> None:
    bounds = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    tau = 0.1
    points = np.array([[0.5, 0.5, 0.5], [1.05, 0.5, 0.5], [1.2, 0.5, 0.5], [0.5, 0.5, 0.05],
                       [0.5, 0.5, 0.05]])
    dist = np.array([0.0, 0.05, 0.2, 0.3, 0.02])
    outside, ground = crop(points, bounds, tau, dist)
    assert outside.tolist() == [False, False, True, False, False]
    assert ground.tolist() == [False, False, False, True, False]


def test_observing_images_count_distinct_images_of_on_surface_points() -> None:
    point_patch = np.array([0, 0, 1, 2])
    on_surface = np.array([True, True, True, False])
    track_point = np.array([0, 0, 1, 1, 2, 3, 3])
    track_image = np.array([1, 2, 2, 3, 5, 1, 2])
    counts = observing_image_counts(point_patch, on_surface, track_point, track_image, 4)
    assert counts.tolist() == [3, 1, 0, 0]


def test_pose_errors() -> None:
    angle = np.radians(10.0)
    rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                   [0, 0, 1]])
    r_true = np.eye(3)[None]
    t_true = np.array([[0.0, 0.0, 1.0]])  # centre (0, 0, -1)
    r_est = rz[None]
    t_est = -(r_est[0] @ np.array([0.0, 0.3, -1.0]))[None]  # centre (0, 0.3, -1)
    pos, rot = pose_errors(r_est, t_est, r_true, t_true)
    assert pos[0] == pytest.approx(0.3)
    assert rot[0] == pytest.approx(10.0)


# -- the stage on a box scene -----------------------------------------------------------------

@pytest.fixture(scope="module")
def box_scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("box")
    mesh_path = root / "box.ply"
    mesh_path.write_bytes(trimesh.creation.box([1.0, 1.0, 1.0]).export(file_type="ply"))
    build_scene(mesh_path, root / "scene", SceneSettings(patches=200, texture_size=256))
    return root / "scene"


def make_plan(root: Path, scene_dir: Path, counts: np.ndarray, gamma: int = 2) -> Path:
    plan = {"schema": "vpsim.plan/1", "method": "sampling", "gamma": gamma, "seed": 0,
            "scene": {"name": "box", "mesh": str(scene_dir / "target.ply"),
                      "patches": str(scene_dir / "patches.ply"), "n_patches": len(counts)},
            "coverage": float(np.mean(counts >= gamma)), "patch_counts": counts.tolist(),
            "viewpoints": [{"id": 0, "position": [2.0, 0.0, 0.5],
                            "direction": [-1.0, 0.0, 0.0]}]}
    path = root / "plan" / "plan.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan))
    return path


def make_recon(root: Path, points: np.ndarray | None, failure: str | None = None) -> Path:
    recon = root / "recon"
    recon.mkdir(parents=True, exist_ok=True)
    if points is not None:
        colours = np.full((len(points), 4), 200, dtype=np.uint8)
        (recon / "points.ply").write_bytes(
            trimesh.PointCloud(points, colors=colours).export(file_type="ply"))
    summary = {"schema": "vpsim.recon/1", "flight": "../flight", "n_images": 4,
               "registered": 0 if failure else 4,
               "registered_names": [] if failure else [f"vp_{i:04d}.png" for i in range(4)],
               "unregistered_names": [f"vp_{i:04d}.png" for i in range(4)] if failure else [],
               "missing_images": [], "n_points": 0 if points is None else len(points),
               "mean_reprojection_error_px": None, "alignment": {}, "dense": {},
               "timings_s": {}, "failure": failure}
    (recon / "summary.json").write_text(json.dumps(summary))
    return recon


def half_box_points(scene_dir: Path, count: int = 60_000) -> np.ndarray:
    """Points on the box's surface where x < 0 (none on the bottom), points on the ground under
    the box (on its bottom face: kept) and two far away (cropped)."""
    target = load_scene(scene_dir).target
    points, _ = trimesh.sample.sample_surface(target, count, seed=5)
    points = points[(points[:, 0] < 0.0) & (points[:, 2] > 1e-6)]
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-0.5, 0.5, (300, 2)), np.zeros(300)]
    far = np.array([[5.0, 5.0, 5.0], [0.0, 0.0, 3.0]])
    return np.vstack([points, ground, far])


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_run_evaluation_on_a_half_reconstructed_box(tmp_path: Path, box_scene: Path) -> None:
    scene = load_scene(box_scene)
    n = scene.n_patches
    centroids = scene.patch_centroids
    counts = np.where(centroids[:, 1] < 0.0, 3, 1)  # the plan claims the y < 0 half
    plan = make_plan(tmp_path, box_scene, counts)
    recon = make_recon(tmp_path, half_box_points(box_scene))
    tau = 0.03  # well above the spacing of the points
    metrics_path = run_evaluation(plan, recon, tmp_path / "eval", tau, samples=SAMPLES)
    assert metrics_path == tmp_path / "eval" / "metrics.json"
    m = json.loads(metrics_path.read_text())
    assert m["schema"] == MetricsRecord.SCHEMA
    assert m["tau_m"] == tau and m["tau_definition"] == "given"
    assert m["claimed_coverage"] == pytest.approx(np.mean(centroids[:, 1] < 0.0))
    assert m["gamma"] == 2 and m["n_patches"] == n
    assert m["failure"] is None
    assert m["precision"] > 0.99
    # x < 0 of the 5 faces is half the area, plus a tau-wide band along x = 0 on 3 faces
    assert 0.5 <= m["completeness"] < 0.5 + 3 * tau / 5 + 0.01
    assert m["accuracy_m"]["median"] < 1e-6
    assert m["points"]["cropped_outside_bbox"] == 2
    assert m["surface_samples"]["count"] == SAMPLES
    assert m["surface_samples"]["ground_faces_excluded"] == 2
    assert m["flight"] is None and m["pose_error"]["n"] == 0
    assert m["n_images"] == 4 and m["registered_images"] == 4
    assert len(m["curve"]) >= 5
    assert [c["tau_m"] for c in m["curve"]] == sorted(c["tau_m"] for c in m["curve"])

    rows = read_csv(tmp_path / "eval" / "patches.csv")
    assert list(rows[0]) == PATCH_COLUMNS
    assert [int(r["patch_id"]) for r in rows] == list(range(n))
    share = np.array([float(r["realised_share"]) for r in rows])
    realised = np.array([r["realised"] == "1" for r in rows])
    claimed = np.array([r["claimed"] == "1" for r in rows])
    assert np.array_equal(claimed, counts >= 2)
    assert np.allclose([float(r["centroid_x"]) for r in rows], centroids[:, 0], atol=1e-5)
    clear = np.abs(centroids[:, 0]) > 0.05
    assert np.all(realised[clear & (centroids[:, 0] < 0)])
    assert not np.any(realised[clear & (centroids[:, 0] > 0)])
    assert np.array_equal(realised, share >= 0.5)
    assert m["patches"]["claimed"] == int(claimed.sum())
    assert m["patches"]["realised"] == int(realised.sum())
    assert m["patches"]["claimed_not_realised"] == int((claimed & ~realised).sum())
    assert m["patches"]["realised_not_claimed"] == int((~claimed & realised).sum())
    assert m["realised_coverage"] == pytest.approx(realised.mean())
    assert all(r["observing_images"] == "" for r in rows)  # no sparse model

    html = (tmp_path / "eval" / "report.html").read_text()
    assert "claimed patches were not realised" in html

    # unchanged inputs: skipped
    before = metrics_path.stat().st_mtime_ns
    run_evaluation(plan, recon, tmp_path / "eval", tau, samples=SAMPLES)
    assert metrics_path.stat().st_mtime_ns == before


def test_failed_reconstruction_still_gives_metrics(tmp_path: Path, box_scene: Path) -> None:
    n = load_scene(box_scene).n_patches
    plan = make_plan(tmp_path, box_scene, np.full(n, 3))
    recon = make_recon(tmp_path, None, failure="only 2 of 32 images registered")
    m = json.loads(run_evaluation(plan, recon, tmp_path / "eval", samples=SAMPLES).read_text())
    assert m["failure"] == "only 2 of 32 images registered"
    assert m["tau_m"] == pytest.approx(0.005 * np.sqrt(3.0))  # the default: 0.5 % of diagonal
    assert m["claimed_coverage"] == 1.0
    assert m["realised_coverage"] == 0.0
    assert m["precision"] == 0.0 and m["completeness"] == 0.0 and m["f_score"] == 0.0
    assert m["accuracy_m"]["median"] is None and m["accuracy_m"]["p90"] is None
    assert m["patches"] == {"claimed": n, "realised": 0, "claimed_not_realised": n,
                            "realised_not_claimed": 0}
    assert m["registered_images"] == 0
    html = (tmp_path / "eval" / "report.html").read_text()
    assert "The reconstruction failed" in html and "only 2 of 32 images registered" in html
    rows = read_csv(tmp_path / "eval" / "patches.csv")
    assert len(rows) == n and all(r["realised"] == "0" for r in rows)


def test_bad_paths_name_the_file(tmp_path: Path, box_scene: Path) -> None:
    n = load_scene(box_scene).n_patches
    with pytest.raises(InputError, match="plan.json"):
        run_evaluation(tmp_path / "nope" / "plan.json", tmp_path, tmp_path / "eval")
    plan = make_plan(tmp_path, box_scene, np.full(n, 3))
    with pytest.raises(InputError, match="summary.json"):
        run_evaluation(plan, tmp_path / "plan", tmp_path / "eval")
    with pytest.raises(InputError, match="norecon"):
        run_evaluation(plan, tmp_path / "norecon", tmp_path / "eval")
    bad = make_plan(tmp_path, box_scene, np.full(n + 1, 3))
    recon = make_recon(tmp_path, None, failure="x")
    with pytest.raises(InputError, match="patch_counts"):
        run_evaluation(bad, recon, tmp_path / "eval")

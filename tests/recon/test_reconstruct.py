"""`vpsim reconstruct` (vpsim.recon.stage) on a small real flight: SfM registration, the Sim3
to the telemetry checked against the true poses, points on the target, known-poses
triangulation, a dense callable, missing images, bad folders and a failed reconstruction;
matching in chunks against pycolmap's exhaustive matching, and the log-following progress."""

import io
import json
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import trimesh
from tqdm import tqdm

from vpsim.cli import main
from vpsim.core.errors import InputError
from vpsim.core.settings import ReconSettings
from vpsim.recon.align import (
    MIN_ALIGNMENT_ERROR_M,
    inlier_threshold,
    ransac_sim3,
    refine_sim3_with_attitudes,
    robust_scale,
    umeyama,
)
from vpsim.recon.flight import load_flight
from vpsim.recon.model import read_points_ply
from vpsim.recon.run import Run
from vpsim.recon.sfm import (
    CHUNK_FILE,
    EXTRACTED_LINE,
    MIN_CHUNK_PAIRS,
    _log_progress,
    extract,
    spatial_pairs,
)
from vpsim.recon.stage import ReconstructionFailed, run_reconstruction

N_VIEWS = 10
IMAGE_SCALE = "0.25"  # 3000 x 2000 -> 750 x 500
GNSS_NOISE_M = 0.01


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A 10-view flight of the statue: the plan's views within the narrowest azimuth window
    (so that they overlap), flown without wind, with 1 cm telemetry noise."""
    work = tmp_path_factory.mktemp("recon")
    # the paper's plain cover: this fixture tests the reconstruction of a fixed set of views,
    # so it must not move with the planner's defaults
    assert main(["-q", "plan", "statue", "-o", str(work / "plan"), "--candidates", "300",
                 "--iterations", "1", "--triangulation-angle", "off", "--view-graph-k", "off",
                 "--no-improve"]) == 0
    plan = json.loads((work / "plan" / "plan.json").read_text())
    views = plan["viewpoints"]
    azimuth = np.array([np.arctan2(v["position"][1], v["position"][0]) for v in views])
    order = np.argsort(azimuth)
    wrapped = np.concatenate([azimuth[order], azimuth[order] + 2 * np.pi])
    first = int(np.argmin([wrapped[i + N_VIEWS - 1] - wrapped[i] for i in range(len(views))]))
    pick = sorted(int(order[(first + k) % len(views)]) for k in range(N_VIEWS))
    plan["viewpoints"] = [views[i] for i in pick]
    subset = work / "plan" / "plan_subset.json"
    subset.write_text(json.dumps(plan))
    # ... nor with the default conditions (the rendering of before; under overcast one of the
    # 9 registered centres once fell outside the Sim3's 5 cm)
    assert main(["-q", "fly", str(subset), "-o", str(work / "flight"), "--wind", "0",
                 "--gusts", "0", "--gnss-noise", str(GNSS_NOISE_M), "--image-scale",
                 IMAGE_SCALE, "--conditions", "ideal"]) == 0
    return work / "flight"


@pytest.fixture(scope="module")
def captures(flight):
    return json.loads((flight / "captures.json").read_text())


@pytest.fixture(scope="module")
def target(flight, captures):
    plan_path = (flight / captures["plan"]).resolve()
    plan = json.loads(plan_path.read_text())
    mesh = trimesh.load(plan_path.parent / plan["scene"]["mesh"], process=False)
    return mesh, float(plan["scene"]["diagonal_m"])


#: sparse only, every pair matched (the chunked matching is checked against pycolmap's own)
SFM_SETTINGS = ReconSettings(mode="sfm", dense="off", matching="exhaustive")


@pytest.fixture(scope="module")
def sfm(flight, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "recon"
    return run_reconstruction(flight, out, SFM_SETTINGS)


def load_reconstruction(recon_dir):
    """(summary.json, the sparse model in the world frame: None after a failure)."""
    summary = json.loads((recon_dir / "summary.json").read_text())
    sparse = recon_dir / "sparse"
    return summary, pycolmap.Reconstruction(str(sparse)) if sparse.is_dir() else None


def _actual(captures):
    return {c["image"].split("/", 1)[1]: np.array(c["actual"]["position"])
            for c in captures["captures"]}


def test_sfm_registers_and_aligns_to_the_true_poses(sfm, captures):
    summary, rec = load_reconstruction(sfm.parent)
    assert summary["schema"] == "vpsim.recon/1" and summary["failure"] is None
    assert summary["n_images"] == N_VIEWS and summary["missing_images"] == []
    assert summary["registered"] >= 0.8 * N_VIEWS
    assert summary["registered"] == rec.num_reg_images() == len(summary["registered_names"])
    assert sorted(summary["registered_names"] + summary["unregistered_names"]) == sorted(
        _actual(captures))
    assert 0 < summary["mean_reprojection_error_px"] < 1.0
    assert summary["mean_track_length"] > 2
    assert summary["matching"]["method"] == "exhaustive"
    camera = next(iter(rec.cameras.values()))
    k = captures["camera"]
    np.testing.assert_allclose(camera.params, [k["fx"], k["fy"], k["cx"] + 0.5,
                                               k["cy"] + 0.5], atol=1e-9)  # held fixed
    alignment = summary["alignment"]
    assert alignment["target"] == "telemetry"
    assert alignment["n_inliers"] == summary["registered"]
    assert alignment["residuals_m"]["max"] < 0.05
    # the model (in the world frame after the Sim3 from telemetry) against the TRUE poses
    actual = _actual(captures)
    errors = [np.linalg.norm(image.projection_center() - actual[image.name])
              for image in rec.images.values() if image.has_pose]
    assert len(errors) == summary["registered"] and max(errors) < 0.05
    timings, cpu = summary["timings_s"], summary["cpu_s"]
    assert timings["total"] >= timings["extraction"] + timings["matching"] > 0
    assert set(cpu) == set(timings) and cpu["total"] >= cpu["extraction"] > 0
    assert summary["dense"] == {"method": "off", "n_points": 0}


def test_sfm_points_lie_on_the_target_and_the_ground(sfm, target):
    mesh, diagonal = target
    summary, rec = load_reconstruction(sfm.parent)
    points, colours = read_points_ply(sfm.parent / "sparse.ply")
    assert len(points) == summary["n_points"] == rec.num_points3D() > 50
    assert colours.shape == (len(points), 3) and colours.max() > 0
    above = points[points[:, 2] > 0.01 * diagonal]
    assert len(above) > 20
    _, distance, _ = trimesh.proximity.closest_point(mesh, above[:2000])
    assert np.median(distance) < 0.01 * diagonal
    # the ground's points within the same 1 % as the target's: SfM is multi-threaded, and a
    # CI run once put its 16 ground points 1.4 cm (0.57 %) off the plane, well inside the
    # Sim3's 5 cm
    ground = points[points[:, 2] <= 0.01 * diagonal]
    if len(ground):
        assert np.median(np.abs(ground[:, 2])) < 0.01 * diagonal
    np.testing.assert_array_equal(read_points_ply(sfm.parent / "points.ply")[0], points)
    log_text = (sfm.parent / "colmap.log").read_text(errors="replace")
    assert "sift" in log_text.lower() and "bundle" in log_text.lower()


def test_a_current_reconstruction_is_skipped(sfm, flight):
    before = sfm.stat().st_mtime_ns
    assert run_reconstruction(flight, sfm.parent, SFM_SETTINGS) == sfm
    assert sfm.stat().st_mtime_ns == before


def _verified_pairs(db_path: Path) -> tuple[int, set[int]]:
    """The database's verified-pair count and the ids of the pairs with inlier matches."""
    with pycolmap.Database.open(db_path) as db:
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
        with_inliers = {p for p, k in zip(pair_ids, inliers, strict=True) if k > 0}
        return db.num_verified_image_pairs(), with_inliers


def test_matching_in_chunks_verifies_what_exhaustive_matching_does(sfm, tmp_path):
    out = sfm.parent
    summary = json.loads(sfm.read_text())
    pairs = (out / "pairs.txt").read_text().splitlines()
    assert len(pairs) == summary["matching"]["n_pairs"] == N_VIEWS * (N_VIEWS - 1) // 2
    assert len(pairs) > MIN_CHUNK_PAIRS  # so matched in more than one chunk
    assert not (out / CHUNK_FILE).exists()
    exhaustive = tmp_path / "exhaustive.db"
    shutil.copy(out / "database.db", exhaustive)
    with pycolmap.Database.open(exhaustive) as db:
        db.clear_matches()
        db.clear_two_view_geometries()
    pycolmap.match_exhaustive(exhaustive)
    chunked, reference = _verified_pairs(out / "database.db"), _verified_pairs(exhaustive)
    assert chunked == reference and len(reference[1]) > N_VIEWS
    assert summary["matching"]["n_verified_pairs"] == len(reference[1])  # with inliers


def test_sift_without_upsampling_finds_fewer_keypoints(sfm, flight, tmp_path):
    """--no-sift-upsampling (first octave 0) extracts from the images as they are: fewer,
    coarser features than COLMAP's default, which doubles each image first."""
    upsampled = json.loads(sfm.read_text())["n_keypoints"]
    run = Run(load_flight(flight), tmp_path, replace(SFM_SETTINGS, sift_upsampling=False),
              None)
    extract(run)
    assert 0 < run.summary.n_keypoints < 0.8 * upsampled


def test_max_features_caps_each_images_keypoints(sfm, flight, tmp_path):
    """--max-features N keeps at most N SIFT features an image (matching's cost grows with
    their square); COLMAP gives a feature up to two orientations, each a keypoint."""
    run = Run(load_flight(flight), tmp_path, replace(SFM_SETTINGS, max_features=500), None)
    extract(run)
    assert 500 * N_VIEWS <= run.summary.n_keypoints <= 2 * 500 * N_VIEWS
    assert json.loads(sfm.read_text())["n_keypoints"] > 2 * run.summary.n_keypoints


def test_the_command_line_sets_the_features_and_the_stereo_check():
    from vpsim.cli import build_parser, recon_settings_from_args

    args = build_parser().parse_args(["reconstruct", "F", "-o", "O", "--max-features", "1500",
                                      "--stereo-lr-check"])
    settings = recon_settings_from_args(args)
    assert settings.max_features == 1500 and settings.stereo_lr_check
    default = recon_settings_from_args(build_parser().parse_args(["reconstruct", "F", "-o",
                                                                  "O"]))
    assert default.max_features == ReconSettings().max_features and not default.stereo_lr_check


def _wait_for(bar: tqdm, n: int) -> int:
    deadline = time.monotonic() + 5.0
    while bar.n < n and time.monotonic() < deadline:
        time.sleep(0.01)
    return bar.n


def test_log_progress_follows_the_lines_appended_to_a_log(tmp_path):
    path = tmp_path / "colmap.log"
    path.write_text("Processed file [7/9]\n")  # before the block: not counted

    def append(text: str) -> None:
        with open(path, "a") as handle:
            handle.write(text)

    bar = tqdm(total=9, file=io.StringIO(), disable=False)
    with _log_progress(path, EXTRACTED_LINE, bar, interval_s=0.01):
        time.sleep(0.05)
        assert bar.n == 0
        append("I1214 feature_extraction.cc:270] Processed file [2/9]\nnoise\n")
        assert _wait_for(bar, 2) == 2
        append("Processed fi")  # a line written in two parts
        time.sleep(0.05)
        append("le [5/9]\n")
        assert _wait_for(bar, 5) == 5
    assert bar.n == 9  # the block returned: the bar ends at its total
    bar = tqdm(total=9, file=io.StringIO(), disable=False)
    with pytest.raises(RuntimeError), _log_progress(path, EXTRACTED_LINE, bar):
        append("Processed file [3/9]\n")
        raise RuntimeError("the native call failed")
    assert bar.n == 3  # the lines written before it failed, read as it stopped
    assert not any(t.name.startswith("log progress") for t in threading.enumerate())


@pytest.fixture(scope="module")
def known_poses(flight, tmp_path_factory):
    """Known-poses mode on a copy of the flight with one image deleted, with a stand-in dense
    callable (it records its arguments and returns the model's points, shifted)."""
    work = tmp_path_factory.mktemp("known")
    copy = work / "flight"
    shutil.copytree(flight, copy)
    gone = sorted((copy / "images").iterdir())[0]
    gone.unlink()
    calls = []

    def dense(rec, image_dir, mask_paths, out_dir, settings, times=None):
        calls.append((rec.num_reg_images(), Path(image_dir), dict(mask_paths), Path(out_dir)))
        xyz = np.array([p.xyz for p in rec.points3D.values()]) + [0.0, 0.0, 10.0]
        return xyz, np.full((len(xyz), 3), 7, np.uint8)

    path = run_reconstruction(copy, work / "recon",
                              ReconSettings(mode="known-poses", dense="cpu"), dense=dense)
    return path, gone.name, calls, copy


def test_known_poses_triangulates_at_the_telemetry_poses(known_poses, captures, target):
    path, gone, calls, _ = known_poses
    summary, rec = load_reconstruction(path.parent)
    assert summary["mode"] == "known-poses" and summary["failure"] is None
    assert summary["registered"] == N_VIEWS - 1 and summary["n_points"] > 50
    telemetry = {c["image"].split("/", 1)[1]: c["telemetry"]["cam_from_world"]
                 for c in captures["captures"]}
    for image in rec.images.values():
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), telemetry[image.name]["R"],
                                   atol=1e-9)
        np.testing.assert_allclose(pose.translation, telemetry[image.name]["t"], atol=1e-9)
    mesh, diagonal = target
    points, _ = read_points_ply(path.parent / "sparse.ply")
    above = points[points[:, 2] > 0.01 * diagonal]
    _, distance, _ = trimesh.proximity.closest_point(mesh, above[:2000])
    assert np.median(distance) < 0.01 * diagonal


def test_missing_images_are_named_and_dense_points_used(known_poses):
    path, gone, calls, copy = known_poses
    summary = json.loads(path.read_text())
    assert summary["missing_images"] == [gone] and summary["n_images"] == N_VIEWS
    assert gone not in summary["registered_names"] + summary["unregistered_names"]
    assert len(calls) == 1
    n_reg, image_dir, masks, out_dir = calls[0]
    assert n_reg == N_VIEWS - 1 and image_dir == copy / "images" and out_dir == path.parent
    assert len(masks) == N_VIEWS - 1 and all(p.is_file() for p in masks.values())
    assert summary["dense"]["method"] == "cpu"
    dense_points, dense_colours = read_points_ply(path.parent / "points.ply")
    sparse_points, _ = read_points_ply(path.parent / "sparse.ply")
    assert summary["dense"]["n_points"] == len(dense_points) == len(sparse_points)
    np.testing.assert_allclose(dense_points, sparse_points + [0, 0, 10])
    assert (dense_colours == 7).all()


def test_two_usable_images_fail_with_a_summary(flight, tmp_path):
    copy = tmp_path / "flight"
    shutil.copytree(flight, copy)
    for image in sorted((copy / "images").iterdir())[2:]:
        image.unlink()
    out = tmp_path / "recon"
    with pytest.raises(ReconstructionFailed, match="min_registered"):
        run_reconstruction(copy, out, ReconSettings())
    summary, rec = load_reconstruction(out)
    assert rec is None and "min_registered" in summary["failure"]
    assert len(summary["missing_images"]) == N_VIEWS - 2
    assert not (out / "points.ply").exists()
    with pytest.raises(ReconstructionFailed):  # a current failed record fails again
        run_reconstruction(copy, out, ReconSettings())


def test_not_a_flight_raises_input_error(tmp_path):
    with pytest.raises(InputError, match="captures.json") as info:
        run_reconstruction(tmp_path, tmp_path / "out", ReconSettings())
    assert str(tmp_path) in str(info.value)
    (tmp_path / "captures.json").write_text('{"schema": "vpsim.plan/1"}')
    with pytest.raises(InputError, match="expected a flight's captures.json .*, got a plan.json"):
        run_reconstruction(tmp_path, tmp_path / "out", ReconSettings())
    (tmp_path / "captures.json").write_text("{not json")
    with pytest.raises(InputError, match="got a file that is not JSON"):
        run_reconstruction(tmp_path, tmp_path / "out", ReconSettings())


def test_a_flight_without_images_raises_input_error(flight, tmp_path):
    copy = tmp_path / "flight"
    shutil.copytree(flight, copy)
    shutil.rmtree(copy / "images")
    with pytest.raises(InputError, match="no images"):
        run_reconstruction(copy, tmp_path / "out", ReconSettings())


def test_spatial_pairs_are_symmetric_nearest_neighbours():
    positions = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]], float)
    assert spatial_pairs(positions, 1) == [(0, 1), (1, 2), (2, 3)]
    assert len(spatial_pairs(positions, 5)) == 6


def _random_rotation(rng: np.random.Generator, std: float = np.pi) -> np.ndarray:
    axis_angle = rng.normal(0.0, std, 3)
    angle = np.linalg.norm(axis_angle)
    k = np.array([[0, -axis_angle[2], axis_angle[1]], [axis_angle[2], 0, -axis_angle[0]],
                  [-axis_angle[1], axis_angle[0], 0]]) / max(angle, 1e-12)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def test_attitudes_sharpen_the_sim3_rotation():
    """32 cameras on a 1.5 m ring, 1 cm position noise, 0.1 degree attitude noise: the
    rotation refined with the attitudes is several times closer to the truth."""
    rng = np.random.default_rng(3)
    scale, rotation, translation = 0.8, _random_rotation(rng), np.array([5.0, -2.0, 1.0])
    errors_positions, errors_refined = [], []
    for _ in range(20):
        angles = rng.uniform(0, 2 * np.pi, 32)
        world = np.stack([1.5 * np.cos(angles), 1.5 * np.sin(angles),
                          rng.uniform(0.3, 2.0, 32)], axis=1)
        model = (world - translation) @ rotation / scale  # inverse of world = s R model + t
        world_rot = np.array([_random_rotation(rng) for _ in range(32)])  # cam_from_world
        model_rot = world_rot @ rotation  # the same cameras in the model frame
        noisy_world = world + rng.normal(0, 0.01, world.shape)
        noisy_rot = np.array([_random_rotation(rng, np.radians(0.1)) @ r for r in world_rot])
        s0, r0, t0 = umeyama(model, noisy_world)
        s1, r1, t1 = refine_sim3_with_attitudes(model, noisy_world, model_rot, noisy_rot, r0,
                                                0.01, 0.1)
        errors_positions.append(_angle_deg(r0, rotation))
        errors_refined.append(_angle_deg(r1, rotation))
        assert s1 == pytest.approx(scale, rel=0.01)
        np.testing.assert_allclose(s1 * model @ r1.T + t1, world, atol=0.03)
    assert np.median(errors_refined) < 0.4 * np.median(errors_positions)
    # exact telemetry: exact similarity
    s, r, t = refine_sim3_with_attitudes(model, world, model_rot, world_rot,
                                         umeyama(model, world)[1], 0.0, 0.0)
    assert s == pytest.approx(scale, rel=1e-6) and _angle_deg(r, rotation) < 1e-4
    np.testing.assert_allclose(t, translation, atol=1e-6)


def test_ransac_sim3_recovers_a_similarity_despite_outliers():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                         [0, 0, 1]])
    dst = 2.5 * src @ rotation.T + [1, 2, 3] + rng.normal(0, 0.001, (30, 3))
    dst[:5] += 3.0  # outliers
    scale, r, t = ransac_sim3(src, dst, 0.01)
    assert scale == pytest.approx(2.5, rel=1e-3)
    np.testing.assert_allclose(r, rotation, atol=1e-3)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-2)
    s2, r2, _ = umeyama(src[5:], dst[5:])
    assert s2 == pytest.approx(2.5, rel=1e-3)


def test_the_inlier_threshold_grows_with_the_sfm_error_at_the_scene_depth():
    """A statue seen from 3 m: the SfM's centre error (0.3 px of 833 px, ~1 mm) is nothing
    against RTK noise and the 5 cm floor holds; a tower seen from 40 m (0.34 px of 556 px:
    2.4 cm) needs three standard deviations of both."""
    assert inlier_threshold(0.015, 0.3, 3.0, 833.0) == MIN_ALIGNMENT_ERROR_M
    tower = inlier_threshold(0.015, 0.335, 39.3, 556.0)
    assert tower == pytest.approx(3 * np.hypot(0.015, 39.3 * 0.335 / 556.0))
    assert 0.08 < tower < 0.09
    assert inlier_threshold(0.5, 0.3, 3.0, 833.0) == pytest.approx(1.5, rel=1e-3)
    assert inlier_threshold(0.015, 0.3, float("nan"), 833.0) == MIN_ALIGNMENT_ERROR_M


def test_robust_scale_ignores_outliers():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(40, 3))
    dst = 22.0 * src + rng.normal(0, 1e-3, (40, 3))
    dst[::9] += 50.0  # five wild positions
    assert robust_scale(src, dst) == pytest.approx(22.0, rel=0.05)
    assert robust_scale(src[:1], dst[:1]) == 1.0


def test_a_failed_dense_step_is_tried_again(flight, tmp_path):
    """A dense stereo that fails (a transient error) is recorded, and the next run on the same
    folder does not take the record as current: it reconstructs again and the step succeeds."""
    calls = []

    def flaky_dense(rec, image_dir, masks, out, settings, times=None):
        calls.append(len(calls))
        if len(calls) == 1:
            raise RuntimeError("the GPU ran out of memory")
        points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64)
        return points, np.full((len(points), 3), 128, np.uint8)

    settings = ReconSettings(mode="sfm", dense="cpu")
    out = tmp_path / "recon"
    first = json.loads(run_reconstruction(flight, out, settings, dense=flaky_dense).read_text())
    assert "RuntimeError" in first["dense"]["error"]
    second = json.loads(run_reconstruction(flight, out, settings, dense=flaky_dense).read_text())
    assert len(calls) == 2
    assert "error" not in second["dense"] and second["dense"]["n_points"] > 100
    assert second["points"] == "points.ply (dense)"
    # now current: a third run is skipped
    run_reconstruction(flight, out, settings, dense=flaky_dense)
    assert len(calls) == 2

"""The headless renderer: calibration (K and pose exactly), mask, depth, texture, distortion.

Real TinyRenderer renders of the statue scene (built once, small patch count); deterministic.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pybullet
import pytest
import trimesh
from pinhole import fill_triangles, project, silhouette

from vpsim.core.camera import Intrinsics, poses
from vpsim.core.settings import SceneSettings
from vpsim.fly.sim import render as R
from vpsim.fly.sim.render import Renderer, projection_matrix, view_matrix
from vpsim.scene.stage import build_scene, load_scene

STATUE = Path(__file__).resolve().parents[2] / "scenes" / "statue.ply"
LOOK_AT = np.array([0.0, 0.0, 0.84])

INTRINSICS = [
    Intrinsics(1000, 667, 833.0, 833.0, 499.5, 333.0),  # the flight's usual size
    Intrinsics(641, 479, 700.0, 610.0, 290.3, 260.8),  # odd size, off-centre, fx != fy
    Intrinsics(333, 201, 300.0, 330.0, 180.25, 90.6),
]
POSITIONS = [np.array([3.0, -4.0, 2.0]), np.array([-2.5, 1.5, 4.0]), np.array([0.3, 3.5, 0.9])]


def distort_points(points_uv: np.ndarray, intrinsics: Intrinsics, k1: float, k2: float
                   ) -> np.ndarray:
    """Ideal pixel coordinates (N, 2) -> distorted ones (N, 2), OpenCV radial model (k1, k2)."""
    uv = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    x = (uv[:, 0] - intrinsics.cx) / intrinsics.fx
    y = (uv[:, 1] - intrinsics.cy) / intrinsics.fy
    r2 = x * x + y * y
    s = 1.0 + k1 * r2 + k2 * r2 * r2
    return np.stack([intrinsics.fx * x * s + intrinsics.cx,
                     intrinsics.fy * y * s + intrinsics.cy], axis=1)


def _pose(position: np.ndarray, target: np.ndarray = LOOK_AT) -> tuple[np.ndarray, np.ndarray]:
    d = target - position
    rot, t = poses(position[None], (d / np.linalg.norm(d))[None])
    return rot[0], t[0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("statue")
    # texture 1024: the atlas holds all 8118 faces, so the render mesh is the target surface
    return load_scene(build_scene(STATUE, out, SceneSettings(patches=300, texture_size=1024)))


# --------------------------------------------------------------------------------------------
# helpers


def _add_markers(client: int, intrinsics: Intrinsics, rot: np.ndarray, t: np.ndarray,
                 rng: np.random.Generator, margin: int = 24, cell: int = 40,
                 radius_px: float = 5.0) -> tuple[list[int], np.ndarray]:
    """Small spheres, one body each, 0.6-1.5 m in front of the camera (nearer than the
    statue), one per image grid cell (blobs never overlap). Returns (uids, world points)."""
    uids, points = [], []
    centre = -rot.T @ t
    kinv = np.linalg.inv(intrinsics.matrix)
    rows = range(margin, intrinsics.height - margin - cell // 2, cell)
    cols = range(margin, intrinsics.width - margin - cell // 2, cell)
    keep = min(1.0, 30.0 / (len(rows) * len(cols)))  # ~30 markers per image
    for v0 in rows:
        for u0 in cols:
            if rng.random() > keep:
                continue
            uv = np.array([u0 + rng.uniform(8, cell - 8), v0 + rng.uniform(8, cell - 8), 1.0])
            depth = rng.uniform(0.6, 1.5)
            point = centre + rot.T @ (kinv @ uv * depth)
            radius = radius_px * depth / intrinsics.fx
            if point[2] < 2 * radius:
                continue
            visual = pybullet.createVisualShape(pybullet.GEOM_SPHERE, radius=radius,
                                                rgbaColor=[1, 0, 0, 1], physicsClientId=client)
            uids.append(pybullet.createMultiBody(0.0, -1, visual, basePosition=point.tolist(),
                                                 physicsClientId=client))
            points.append(point)
    return uids, np.array(points)


def _segmentation(client: int, renderer: Renderer, intrinsics: Intrinsics, rot, t):
    """The raw segmentation buffer with the renderer's matrices."""
    _, _, _, _, seg = pybullet.getCameraImage(
        intrinsics.width, intrinsics.height, viewMatrix=view_matrix(rot, t),
        projectionMatrix=projection_matrix(intrinsics, renderer.near, renderer.far),
        renderer=pybullet.ER_TINY_RENDERER, physicsClientId=client)
    return np.asarray(seg).reshape(intrinsics.height, intrinsics.width)


def _centroids(seg: np.ndarray, uids: list[int]) -> np.ndarray:
    out = np.full((len(uids), 2), np.nan)
    for k, uid in enumerate(uids):
        ys, xs = np.nonzero(seg == uid)
        if len(xs) >= 20:
            out[k] = xs.mean(), ys.mean()
    return out


def _rasterise(mesh: trimesh.Trimesh, intrinsics: Intrinsics, rot, t) -> np.ndarray:
    return silhouette(mesh.vertices, mesh.faces, intrinsics, rot, t)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero(a & b) / max(1, np.count_nonzero(a | b)))


# --------------------------------------------------------------------------------------------
# matrices


def test_projection_matrix_maps_pixels_to_tinyrenderer_window():
    """u -> window x = u, v -> window y = H - 1 - v, for any principal point."""
    k = Intrinsics(641, 479, 700.0, 610.0, 290.3, 260.8)
    near, far = 0.05, 300.0
    p = np.array(projection_matrix(k, near, far)).reshape(4, 4, order="F")
    cam_cv = np.array([[0.3, -0.2, 2.0], [-1.0, 0.7, 5.0], [0.0, 0.0, 1.0]])
    cam_gl = np.c_[cam_cv * [1, -1, -1], np.ones(3)]
    clip = cam_gl @ p.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.c_[(ndc[:, 0] + 1) / 2 * k.width, (ndc[:, 1] + 1) / 2 * k.height]
    u = k.fx * cam_cv[:, 0] / cam_cv[:, 2] + k.cx
    v = k.fy * cam_cv[:, 1] / cam_cv[:, 2] + k.cy
    np.testing.assert_allclose(window[:, 0], u, atol=1e-9)
    np.testing.assert_allclose(window[:, 1], k.height - 1 - v, atol=1e-9)
    d = (ndc[:, 2] + 1) / 2
    np.testing.assert_allclose(R.depth_to_metric(d, near, far), cam_cv[:, 2], rtol=1e-5)


def test_view_matrix_is_opencv_to_gl():
    rot, t = _pose(np.array([3.0, -4.0, 2.0]))
    m = np.array(view_matrix(rot, t)).reshape(4, 4, order="F")
    x = np.array([0.2, -0.1, 1.0, 1.0])
    cv = rot @ x[:3] + t
    np.testing.assert_allclose(m @ x, [cv[0], -cv[1], -cv[2], 1.0], atol=1e-12)


def test_distort_points_matches_opencv():
    k = Intrinsics(641, 479, 700.0, 610.0, 290.3, 260.8)
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [641, 479], size=(50, 2))
    ours = distort_points(pts, k, -0.12, 0.03)
    norm = np.c_[(pts[:, 0] - k.cx) / k.fx, (pts[:, 1] - k.cy) / k.fy, np.ones(50)]
    ref, _ = cv2.projectPoints(norm, np.zeros(3), np.zeros(3), k.matrix,
                               np.array([-0.12, 0.03, 0.0, 0.0]))
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)
    r_u = np.hypot(norm[:, 0], norm[:, 1])
    r_d = r_u * (1 - 0.12 * r_u**2 + 0.03 * r_u**4)
    back, ok = R.undistort_radius(r_d, -0.12, 0.03)
    assert ok.all()
    np.testing.assert_allclose(back, r_u, atol=1e-12)


# --------------------------------------------------------------------------------------------
# renders


@pytest.mark.parametrize("intrinsics", INTRINSICS, ids=lambda k: f"{k.width}x{k.height}")
def test_calibration_markers_land_on_their_projections(client, renderer, intrinsics):
    rng = np.random.default_rng(intrinsics.width)
    errors = []
    for position in POSITIONS:
        rot, t = _pose(position)
        uids, points = _add_markers(client, intrinsics, rot, t, rng)
        try:
            seg = _segmentation(client, renderer, intrinsics, rot, t)
            frame = renderer.render(intrinsics, rot, t)
        finally:
            for uid in uids:
                pybullet.removeBody(uid, physicsClientId=client)
        found = _centroids(seg, uids)
        assert np.isfinite(found).all(), "every marker is visible"
        assert not frame.mask[seg != renderer.target_uid].any()
        uv, _ = project(points, rot[None], t[None], intrinsics)
        errors.append(np.linalg.norm(found - uv[0], axis=1))
    errors = np.concatenate(errors)
    print(f"\ncalibration {intrinsics.width}x{intrinsics.height}: {len(errors)} markers, "
          f"max {errors.max():.3f} px, mean {errors.mean():.3f} px")
    assert len(errors) >= 40
    assert errors.max() < 0.5
    assert errors.mean() <= 0.2


VIEWS = [
    (np.array([3.0, -4.0, 2.0]), LOOK_AT),
    (np.array([-2.0, -2.0, 3.5]), np.array([0.0, 0.0, 0.6])),
    (np.array([0.5, 2.5, 1.0]), np.array([0.0, 0.0, 1.2])),
    (np.array([0.2, -0.3, 4.5]), np.array([0.0, 0.0, 0.0])),
]


@pytest.mark.parametrize("view", range(len(VIEWS)))
def test_mask_matches_projected_target(renderer, scene, view):
    k = Intrinsics(641, 479, 520.0, 540.0, 330.2, 228.7)
    rot, t = _pose(*VIEWS[view])
    frame = renderer.render(k, rot, t)
    expected = _rasterise(scene.target, k, rot, t)
    iou = _iou(frame.mask, expected)
    print(f"\nmask IoU view {view}: {iou:.6f} ({np.count_nonzero(expected)} px)")
    assert np.count_nonzero(expected) > 5000
    assert iou >= 0.98


def test_depth_is_metric_on_target_and_ground(renderer, scene):
    k = Intrinsics(641, 479, 520.0, 540.0, 330.2, 228.7)
    rot, t = _pose(np.array([2.5, -3.0, 2.2]))
    frame = renderer.render(k, rot, t)
    centre = -rot.T @ t
    rng = np.random.default_rng(3)
    inner = cv2.erode(frame.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ys, xs = np.nonzero(inner)
    pick = rng.choice(len(xs), size=40, replace=False)
    pix = np.c_[xs[pick], ys[pick], np.ones(40)]
    rays = (rot.T @ (np.linalg.inv(k.matrix) @ pix.T)).T
    hits, index_ray, _ = scene.target.ray.intersects_location(
        np.repeat(centre[None], 40, axis=0), rays, multiple_hits=False)
    z = (hits - centre) @ rot[2]
    rendered = frame.depth_m[ys[pick][index_ray], xs[pick][index_ray]]
    err = np.abs(rendered - z)
    print(f"\ndepth on target: max error {err.max() * 1e3:.3f} mm at {z.min():.2f}-{z.max():.2f} m")
    assert len(z) >= 30
    # a pixel's ray may graze an edge the raster treats differently: most within 1 mm / m
    assert np.median(err / z) < 1e-3
    assert np.mean(err / z < 1e-3) >= 0.9
    # ground: the plane z = 0 in the lower image part, away from the target
    ground = ~frame.mask & np.isfinite(frame.depth_m)
    ground[: k.height // 2] = False
    ys, xs = np.nonzero(ground)
    pix = np.c_[xs, ys, np.ones(len(xs))][:: max(1, len(xs) // 200)]
    rays = (rot.T @ (np.linalg.inv(k.matrix) @ pix.T)).T
    s = -centre[2] / rays[:, 2]
    z = s * (rays @ rot[2])
    rendered = frame.depth_m[pix[:, 1].astype(int), pix[:, 0].astype(int)]
    assert np.all(np.abs(rendered - z) < 1e-3 * z)


def test_target_ground_and_sky_are_textured(renderer):
    k = Intrinsics(1000, 667, 833.0, 833.0, 499.5, 333.0)
    rot, t = _pose(np.array([0.0, -4.0, 1.6]), np.array([0.0, 0.0, 1.6]))  # at the horizon
    frame = renderer.render(k, rot, t)
    grey = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    local = np.abs(cv2.Laplacian(grey, cv2.CV_32F, ksize=3))
    inner = cv2.erode(frame.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert inner.sum() > 10000
    assert local[inner].mean() > 8.0, "the target is textured, not one flat colour"
    assert grey[inner].std() > 20.0
    ground = np.isfinite(frame.depth_m) & ~frame.mask
    ground_inner = cv2.erode(ground.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    lower = ground_inner.copy()
    lower[: int(k.height * 0.75)] = False
    assert lower.sum() > 0.8 * (k.height * 0.25 - 4) * k.width * 0.6, "ground fills the bottom"
    assert local[lower].mean() > 8.0, "the ground is textured"
    sky = ~np.isfinite(frame.depth_m)
    assert sky[: k.height // 4].mean() > 0.9, "sky above the horizon"
    assert not np.all(frame.rgb[sky] == 255), "the background is not TinyRenderer's white"
    top = frame.rgb[: k.height // 4][sky[: k.height // 4]]
    assert np.all(top[:, 2] > top[:, 0]), "a blue-ish sky above the horizon"
    assert not frame.mask[sky].any()


def test_render_is_deterministic(client, scene, renderer):
    k = Intrinsics(333, 201, 300.0, 330.0, 180.25, 90.6)
    rot, t = _pose(np.array([2.0, 2.0, 2.0]))
    a = renderer.render(k, rot, t)
    other = Renderer(client, scene, seed=0)
    renderer_bodies = [renderer.target_uid, *renderer.ground_uids]
    try:
        for uid in renderer_bodies:  # hide the module's renderer
            pybullet.changeVisualShape(uid, -1, rgbaColor=[1, 1, 1, 0], physicsClientId=client)
        b = other.render(k, rot, t)
    finally:
        for uid in renderer_bodies:
            pybullet.changeVisualShape(uid, -1, rgbaColor=[1, 1, 1, 1], physicsClientId=client)
        other.close()
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)


@pytest.mark.parametrize("size", [None, 30.0])
def test_ground_levels_meet_without_gaps(scene, size):
    """Looking straight down at the edges between ground levels: ground everywhere."""
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        r = Renderer(cid, scene, seed=2, ground_size_m=size)
        sides = R.ground_levels(r.diagonal, r.ground_size)
        assert len(sides) >= 2 and sides[-1] == pytest.approx(r.ground_size)
        k = Intrinsics(321, 241, 200.0, 200.0, 160.0, 120.0)
        for side in sides[:-1]:
            for spot in ([side / 2, 0.0], [side / 2, side / 2], [0.0, -side / 2]):
                pos = np.array([spot[0], spot[1], side * 0.6])
                rot, t = _pose(pos, pos - [0.0, 0.0, 1.0])
                frame = r.render(k, rot, t)
                assert np.isfinite(frame.depth_m).all(), f"a gap at {spot}"
        r.close()
    finally:
        pybullet.disconnect(cid)


def test_close_removes_the_bodies(scene):
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        before = pybullet.getNumBodies(physicsClientId=cid)
        r = Renderer(cid, scene, seed=1)
        assert pybullet.getNumBodies(physicsClientId=cid) > before
        r.close()
        assert pybullet.getNumBodies(physicsClientId=cid) == before
    finally:
        pybullet.disconnect(cid)


@pytest.mark.parametrize("k1,k2", [(-0.15, 0.04), (0.12, 0.02)])
def test_distorted_markers_land_on_distorted_projections(client, renderer, scene, k1, k2):
    k = Intrinsics(641, 479, 560.0, 580.0, 330.2, 228.7)
    rng = np.random.default_rng(7)
    errors = []
    for position in POSITIONS[:2]:
        rot, t = _pose(position)
        uids, points = _add_markers(client, k, rot, t, rng, margin=30, radius_px=7.0)
        try:
            ideal_seg = _segmentation(client, renderer, k, rot, t)
            ideal_ids = _centroids(ideal_seg, uids)
            ideal_map, map_x, map_y, valid = R._distortion_maps(k, k1, k2)
            seg_ideal_big = _segmentation(client, renderer, ideal_map, rot, t)
        finally:
            for uid in uids:
                pybullet.removeBody(uid, physicsClientId=client)
        ideal = renderer.render(k, rot, t)  # without the markers, which hide parts of the target
        frame = renderer.render(k, rot, t, distortion=(k1, k2))
        # where each marker lands in the distorted image: its indicator warped like the RGB
        # (bilinear), weighted centroid
        found = np.full((len(uids), 2), np.nan)
        grid_v, grid_u = np.mgrid[0 : k.height, 0 : k.width]
        for j, uid in enumerate(uids):
            weight = cv2.remap((seg_ideal_big == uid).astype(np.float32), map_x, map_y,
                               cv2.INTER_LINEAR, borderValue=0.0)
            if weight.sum() > 20:
                found[j] = (weight * grid_u).sum() / weight.sum(), (weight * grid_v).sum() / (
                    weight.sum())
        uv, _ = project(points, rot[None], t[None], k)
        expected = distort_points(uv[0], k, k1, k2)
        in_image = ((expected >= -0.5) & (expected <= [k.width - 0.5, k.height - 0.5])).all(axis=1)
        inside = in_image & np.isfinite(found).all(axis=1)
        assert inside.sum() >= 5
        errors.append(np.linalg.norm(found[inside] - expected[inside], axis=1))
        assert np.isfinite(ideal_ids).all()
        # the frame's mask is the target mesh projected and distorted (its triangles are small:
        # straight edges stay straight enough), the image differs from the ideal one
        distorted = trimesh.Trimesh(scene.target.vertices, scene.target.faces, process=False)
        uv_v, _ = project(np.asarray(distorted.vertices), rot[None], t[None], k)
        expected_mask = fill_triangles(distort_points(uv_v[0], k, k1, k2), distorted.faces, k.width,
                                       k.height)
        iou = _iou(frame.mask, expected_mask)
        print(f"\ndistorted mask IoU {iou:.4f}")
        assert iou >= 0.98
        assert not np.array_equal(frame.rgb, ideal.rgb)
    errors = np.concatenate(errors)
    print(f"\ndistortion k1={k1} k2={k2}: {len(errors)} markers, max {errors.max():.3f} px, "
          f"mean {errors.mean():.3f} px")
    assert errors.max() < 0.5


def test_frame_time_1000x667(renderer):
    k = Intrinsics(1000, 667, 833.0, 833.0, 499.5, 333.0)
    rot, t = _pose(np.array([3.0, -4.0, 2.0]))
    renderer.render(k, rot, t)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        frame = renderer.render(k, rot, t)
        times.append(time.perf_counter() - t0)
    print(f"\nframe time 1000x667 statue: {min(times) * 1e3:.0f} ms (best of 3), "
          f"{np.mean(times) * 1e3:.0f} ms mean")
    assert frame.rgb.shape == (667, 1000, 3) and frame.rgb.dtype == np.uint8
    assert frame.mask.dtype == bool and frame.depth_m.dtype == np.float32
    assert min(times) < 3.0

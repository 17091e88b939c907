"""CPU multi-view stereo (vpsim.recon.mvs.dense_cpu) on a small flight around a box, with the true
poses: accuracy, completeness, masks, depth maps on disk, and too few images."""

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import trimesh
from scipy.spatial import cKDTree

from vpsim.cli import main
from vpsim.core.settings import ReconSettings
from vpsim.recon.mvs import dense_cpu
from vpsim.recon.mvs_cuda import dense_cuda, points_in_masks


def _cam_from_world(capture):
    pose = capture["actual"]["cam_from_world"]
    return np.array(pose["R"], dtype=float), np.array(pose["t"], dtype=float)


def _visible(mesh, points, normals, R, t, cam):
    """Which points (N, 3) a camera sees unoccluded, inside its image and from the front."""
    Xc = points @ R.T + t
    z = np.where(Xc[:, 2] > 1e-9, Xc[:, 2], np.nan)
    u = cam["fx"] * Xc[:, 0] / z + cam["cx"]
    v = cam["fy"] * Xc[:, 1] / z + cam["cy"]
    ok = (u >= 0) & (v >= 0) & (u <= cam["width"] - 1) & (v <= cam["height"] - 1)
    centre = -R.T @ t
    ray = centre - points
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    ok &= np.sum(ray * normals, axis=1) > 0.1
    idx = np.flatnonzero(ok)
    blocked = mesh.ray.intersects_any(points[idx] + 1e-4 * ray[idx], ray[idx])
    seen = np.zeros(len(points), bool)
    seen[idx[~blocked]] = True
    return seen, np.stack([u, v], axis=1)


def _reconstruction(captures, mesh, n_points=2000, seed=0):
    """A pycolmap model with the true poses and sparse points sampled on the target."""
    cam = captures["camera"]
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="PINHOLE", width=cam["width"], height=cam["height"], camera_id=1,
        params=[cam["fx"], cam["fy"], cam["cx"] + 0.5, cam["cy"] + 0.5]))
    pts, faces = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    normals = mesh.face_normals[faces]
    tracks = [[] for _ in pts]
    for k, capture in enumerate(captures["captures"]):
        R, t = _cam_from_world(capture)
        seen, uv = _visible(mesh, pts, normals, R, t, cam)
        idx = np.flatnonzero(seen)
        image = pycolmap.Image(name=Path(capture["image"]).name, keypoints=uv[idx] + 0.5,
                               camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        for j, p in enumerate(idx):
            tracks[p].append((k + 1, j))
    for p, obs in enumerate(tracks):
        if len(obs) >= 2:
            track = pycolmap.Track()
            for image_id, j in obs:
                track.add_element(image_id, j)
            rec.add_point3D(pts[p], track)
    return rec


@pytest.fixture(scope="module")
def flight(tmp_path_factory, box_plan):
    work = tmp_path_factory.mktemp("mvs")
    assert main(["-q", "fly", str(box_plan / "plan.json"), "-o", str(work / "flight"),
                 "--image-scale", "0.2", "--calm"]) == 0
    plan = json.loads((box_plan / "plan.json").read_text())
    mesh = trimesh.load(box_plan / plan["scene"]["mesh"], force="mesh")
    captures = json.loads((work / "flight" / "captures.json").read_text())
    return work, mesh, captures


@pytest.fixture(scope="module")
def dense(flight):
    work, mesh, captures = flight
    rec = _reconstruction(captures, mesh)
    masks = {Path(c["image"]).name: work / "flight" / c["mask"] for c in captures["captures"]}
    out = work / "dense"
    result = dense_cpu(rec, work / "flight" / "images", masks, out, ReconSettings())
    return result, out


def _target_surface(mesh, captures, n=20000):
    """Samples of the target surface that at least two cameras see (face-down ground faces
    excluded)."""
    down = (mesh.face_normals[:, 2] < -0.9) & (mesh.triangles_center[:, 2] < 1e-3)
    surface = mesh.submesh([np.flatnonzero(~down)], append=True)
    pts, faces = trimesh.sample.sample_surface(surface, n, seed=1)
    normals = surface.face_normals[faces]
    count = np.zeros(len(pts), int)
    for capture in captures["captures"]:
        R, t = _cam_from_world(capture)
        count += _visible(mesh, pts, normals, R, t, captures["camera"])[0]
    return pts[count >= 2]


def test_dense_points_lie_on_the_target_and_cover_it(flight, dense):
    _, mesh, captures = flight
    result, out = dense
    assert result is not None
    points, colours = result
    assert points.ndim == 2 and points.shape[1] == 3 and points.dtype == np.float64
    assert colours.shape == points.shape and colours.dtype == np.uint8
    assert len(points) > 1000
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    _, dist, _ = trimesh.proximity.closest_point(mesh, points[::max(1, len(points) // 5000)])
    assert np.median(dist) < 0.003 * diag
    depth_maps = sorted((out / "depth").glob("*.npy"))
    assert depth_maps
    depth = np.load(depth_maps[0])
    assert depth.dtype == np.float32 and depth.ndim == 2 and np.any(depth > 0)


def test_dense_points_cover_the_visible_target(flight, dense):
    _, mesh, captures = flight
    (points, _), _ = dense
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    gap, _ = cKDTree(points).query(_target_surface(mesh, captures))
    # 10 views of the box give few usable rectified pairs (one view has no partner): 61 %
    # measured; the statue flight reaches 88.7 % at 0.5 % (docs/benchmarks.md)
    assert np.mean(gap < 0.01 * diag) >= 0.55


def _stereo_views(flight):
    """(the sparse points (K, 3), the stereo views of dense_cpu) of the flight's
    reconstruction at the true poses, with its masks."""
    from vpsim.recon import mvs

    work, mesh, captures = flight
    rec = _reconstruction(captures, mesh)
    ids = sorted(rec.point3D_ids())
    xyz = np.array([rec.point3D(i).xyz for i in ids])
    masks = {Path(c["image"]).name: work / "flight" / c["mask"] for c in captures["captures"]}
    views = mvs._load_views(rec, work / "flight" / "images", masks, ReconSettings(),
                            {pid: k for k, pid in enumerate(ids)})
    return xyz, views


def test_each_view_of_a_pair_gets_its_depth_on_the_target(flight):
    """A pair matched each way round (each view with its partner as the reference): both
    depth maps lie on the target and agree where both see it."""
    from vpsim.recon import mvs

    mesh = flight[1]
    xyz, views = _stereo_views(flight)
    a, b = next((i, j) for i, partners in enumerate(mvs._select_neighbours(views, xyz))
                for j in partners)
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    for ref, other in ((views[a], views[b]), (views[b], views[a])):
        depth = mvs._pair_depth(ref, other, xyz, lr_check=False)
        assert depth is not None and np.isfinite(depth).sum() > 1000
        v, u = np.nonzero(np.isfinite(depth))
        rays = ref.ray_grid()[v, u]
        cam = np.column_stack([rays, np.ones(len(u))]) * depth[v, u, None]
        world = (cam - ref.t) @ ref.R  # X = R^T (X_cam - t)
        _, dist, _ = trimesh.proximity.closest_point(mesh, world[::max(1, len(world) // 3000)])
        assert np.median(dist) < 0.003 * diag


def test_the_left_right_check_keeps_a_subset_of_the_depths(flight):
    """Matching the pair a second time, right to left, only removes depths (where the two
    matchings disagree), and the ones it keeps are the same (to the bilinear resampling's
    0.1 %, where a neighbouring disparity it removed weighed in)."""
    from vpsim.recon import mvs

    xyz, views = _stereo_views(flight)
    a, b = next((i, j) for i, partners in enumerate(mvs._select_neighbours(views, xyz))
                for j in partners)
    one_way = mvs._pair_depth(views[a], views[b], xyz, lr_check=False)
    checked = mvs._pair_depth(views[a], views[b], xyz, lr_check=True)
    kept, found = np.isfinite(checked), np.isfinite(one_way)
    assert not np.any(kept & ~found)
    assert 0.3 * found.sum() < kept.sum() < found.sum()
    np.testing.assert_allclose(checked[kept], one_way[kept], rtol=2e-3)


def test_the_disparity_range_comes_from_the_sparse_points_on_the_target(flight):
    """Each view's disparity range is taken from the sparse points it sees inside its target
    mask (the only pixels whose depths are kept): points it sees beside the target (here
    added behind it, outside its mask) do not widen it; without a mask, all of them count."""
    import dataclasses

    from vpsim.recon import mvs

    xyz, views = _stereo_views(flight)
    view = max(views, key=lambda v: len(v.point_ids))
    assert view.mask is not None and len(view.point_ids) >= mvs.MIN_RANGE_POINTS
    # 50 points off the target: pixels outside the mask, three times as far as the target
    v, u = np.nonzero(~view.mask)
    pick = np.random.default_rng(0).choice(len(u), 50, replace=False)
    depth = 3.0 * float(np.median(view.to_cam(xyz[view.point_ids])[:, 2]))
    rays = view.ray_grid()[v[pick], u[pick]]
    cam = np.column_stack([rays, np.ones(len(pick))]) * depth
    background = (cam - view.t) @ view.R
    everything = np.vstack([xyz, background])
    extra = np.arange(len(xyz), len(everything))
    seeing_both = dataclasses.replace(view, point_ids=np.concatenate([view.point_ids, extra]))
    chosen = mvs._target_point_ids(seeing_both, everything)
    assert set(chosen) == set(view.point_ids)  # the target's, none of the background's
    unmasked = dataclasses.replace(seeing_both, mask=None)
    assert set(mvs._target_point_ids(unmasked, everything)) == set(seeing_both.point_ids)


def test_working_scale_is_no_finer_than_the_fused_cloud_keeps(flight):
    """A box seen from 1-4 m keeps its images whole (a pixel there is far finer than a
    quarter voxel only at much larger focal lengths); a working focal length a quarter of
    the camera's shrinks them, down to MIN_WORKING_SIZE px and no further."""
    from vpsim.core.settings import ReconSettings as Settings
    from vpsim.recon import mvs

    work, mesh, captures = flight
    rec = _reconstruction(captures, mesh)
    ids = sorted(rec.point3D_ids())
    xyz = np.array([rec.point3D(i).xyz for i in ids])
    index = {pid: k for k, pid in enumerate(ids)}
    voxel = 0.002
    depth = np.median([np.median(np.linalg.norm(
        xyz - np.array(c["actual"]["position"]), axis=1)) for c in captures["captures"]])
    focal = mvs.footprint_focal(rec, voxel)
    assert focal == pytest.approx(mvs.SAMPLES_PER_VOXEL * depth / voxel, rel=0.25)
    cam = captures["camera"]
    images = work / "flight" / "images"
    whole = mvs._load_views(rec, images, None, Settings(), index, focal)
    assert whole[0].size == (cam["width"], cam["height"])  # 600 x 400: kept
    shrunk = mvs._load_views(rec, images, None, Settings(), index, cam["fx"] / 4)
    assert shrunk[0].size == (mvs.MIN_WORKING_SIZE, round(cam["height"] * 0.8))
    assert shrunk[0].K[0, 0] == pytest.approx(0.8 * cam["fx"])


def test_masks_keep_the_ground_out(flight, dense):
    _, mesh, _ = flight
    (points, _), _ = dense
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    low = points[points[:, 2] < 0.02 * diag]
    if len(low):
        _, dist, _ = trimesh.proximity.closest_point(mesh, low)
        assert np.sum(dist > 0.02 * diag) <= 0.001 * len(points)


def test_fewer_than_two_images_gives_none(flight, tmp_path):
    work, mesh, captures = flight
    one = dict(captures, captures=captures["captures"][:1])
    rec = _reconstruction(one, mesh, n_points=200)
    assert rec.num_reg_images() == 1
    assert dense_cpu(rec, work / "flight" / "images", None, tmp_path, ReconSettings()) is None


def test_cuda_patch_match_needs_cuda_and_masks_filter_points(flight, tmp_path):
    """dense_cuda undistorts the views into a temporary folder and hands them to COLMAP's
    PatchMatch, which this CPU build refuses with a clear error (recorded by the reconstruct
    stage), leaving nothing behind; the mask filter it applies to fused points keeps the
    target and drops the rest."""
    work, mesh, captures = flight
    rec = _reconstruction(captures, mesh)
    masks = {Path(c["image"]).name: work / "flight" / c["mask"] for c in captures["captures"]}
    if not pycolmap.has_cuda:
        with pytest.raises(ValueError, match="CUDA"):
            dense_cuda(rec, work / "flight" / "images", masks, tmp_path, ReconSettings())
        assert not list(tmp_path.iterdir())  # no undistorted images or depth maps left
    on_target = np.asarray(trimesh.sample.sample_surface(mesh, 500, seed=0)[0])
    far = on_target + np.array([0.0, 0.0, 25.0])  # 25 m above: in no view's mask
    keep = points_in_masks(rec, np.vstack([on_target, far]), masks)
    assert keep[:500].mean() > 0.95 and not keep[500:].any()


def test_the_voxel_grid_averages_as_one_pass_would_however_the_points_come():
    """Points added view by view are averaged per voxel exactly as all of them at once."""
    from vpsim.recon.mvs import _VoxelGrid

    rng = np.random.default_rng(5)
    pts = rng.uniform(-3.0, 3.0, (20_000, 3))
    rgb = rng.integers(0, 256, (20_000, 3)).astype(np.uint8)
    whole, parts = _VoxelGrid(0.5), _VoxelGrid(0.5)
    whole.add(pts, rgb)
    for chunk in np.array_split(np.arange(len(pts)), 7):
        parts.add(pts[chunk], rgb[chunk])
    (a, ca), (b, cb) = whole.points(), parts.points()
    order_a, order_b = np.lexsort(a.T), np.lexsort(b.T)
    np.testing.assert_allclose(a[order_a], b[order_b])
    np.testing.assert_array_equal(ca[order_a], cb[order_b])
    assert len(a) == len(np.unique(np.floor(pts / 0.5), axis=0)) == 12 ** 3
    cell = np.all(np.floor(pts / 0.5) == [0, 0, 0], axis=1)  # one voxel by hand
    k = np.flatnonzero(np.all(np.floor(a / 0.5) == [0, 0, 0], axis=1))
    np.testing.assert_allclose(a[k[0]], pts[cell].mean(axis=0))
    assert _VoxelGrid(0.5).points() is None

"""A reconstruction's models and point clouds as numpy arrays: the points of a model
(pycolmap.Reconstruction) and its median depth, the sparse model of a reconstruction folder
(sparse/) read into a :class:`SparseModel`, and the point-cloud PLY files (sparse.ply,
points.ply) written and read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError


@dataclass(frozen=True)
class SparseModel:
    """A sparse model (world frame) as arrays: the posed images, the points and their
    tracks."""

    poses: dict[str, tuple[np.ndarray, np.ndarray]]  # image name: cam_from_world R (3, 3), t (3,)
    points: np.ndarray  # (K, 3) m
    track_point: np.ndarray  # (E,) int, the index into ``points`` of each track element
    track_image: np.ndarray  # (E,) int, the image id of each track element

    @classmethod
    def of(cls, rec: Any) -> SparseModel:
        """The arrays of a pycolmap.Reconstruction."""
        poses = {}
        for image in rec.images.values():
            if image.has_pose:
                matrix = np.asarray(image.cam_from_world().matrix())
                poses[image.name] = (matrix[:, :3], matrix[:, 3])
        track_point, track_image = [], []
        for k, point in enumerate(rec.points3D.values()):
            for element in point.track.elements:
                track_point.append(k)
                track_image.append(element.image_id)
        return cls(poses, model_points(rec)[0], np.asarray(track_point, np.int64),
                   np.asarray(track_image, np.int64))


def model_points(rec: Any) -> tuple[np.ndarray, np.ndarray]:
    """The 3D points (N, 3) float64 and colours (N, 3) uint8 of a pycolmap.Reconstruction."""
    points = rec.points3D
    if not len(points):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    xyz = np.array([p.xyz for p in points.values()], np.float64)
    rgb = np.array([p.color for p in points.values()], np.uint8)
    return xyz, rgb


def median_depth(rec: Any) -> float:
    """The scene's median depth in the model's units: over the registered images, the median
    of each one's median depth (along its optical axis) to the points it observes; NaN
    without any."""
    depths = []
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        xyz = [rec.point3D(p.point3D_id).xyz for p in image.points2D if p.has_point3D()]
        if xyz:
            pose = image.cam_from_world()
            z = np.asarray(xyz) @ np.asarray(pose.rotation.matrix())[2] + pose.translation[2]
            depths.append(float(np.median(z)))
    return float(np.median(depths)) if depths else float("nan")


def load_sparse_model(recon_dir: Path) -> SparseModel | None:
    """The sparse model in ``recon_dir``/sparse (or its 0/ subfolder), None when there is
    none; an unreadable one raises InputError naming it."""
    sparse = Path(recon_dir) / "sparse"
    if not sparse.is_dir():
        return None
    if not (sparse / "images.bin").is_file() and (sparse / "0" / "images.bin").is_file():
        sparse = sparse / "0"
    if not any((sparse / f"images.{ext}").is_file() for ext in ("bin", "txt")):
        return None
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(sparse))
    except Exception as exc:
        raise InputError(f"cannot read the sparse model ({exc})", sparse) from exc
    return SparseModel.of(rec)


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

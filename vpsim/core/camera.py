"""Pinhole camera model (Section III-C): intrinsics, zero-roll orientation, projection (Eq. 5).

Conventions (shared/design.md): camera frame is OpenCV's (x right, y down, z forward); a pose is
``cam_from_world`` (R, t) with ``X_cam = R @ X_world + t``; pixel (0, 0) is the centre of the
top-left pixel, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from vpsim.core.settings import CameraSettings

FULL_FRAME_WIDTH_MM = 36.0
WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, skew 0."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_settings(cls, camera: CameraSettings) -> Intrinsics:
        """Explicit fx, fy (cx, cy default to the image centre) or a 35 mm-equivalent focal."""
        cx = camera.cx if camera.cx is not None else (camera.width - 1) / 2.0
        cy = camera.cy if camera.cy is not None else (camera.height - 1) / 2.0
        if camera.fx is not None and camera.fy is not None:
            return cls(camera.width, camera.height, float(camera.fx), float(camera.fy), cx, cy)
        f = float(camera.focal_35mm) / FULL_FRAME_WIDTH_MM * camera.width
        return cls(camera.width, camera.height, f, f, cx, cy)

    @property
    def matrix(self) -> np.ndarray:
        """K, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        return asdict(self)


def camera_centre(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The camera centres (..., 3) in the world of poses ``cam_from_world`` = (R (..., 3, 3),
    t (..., 3)): -R^T t (one pose or a stack of them, the same numbers either way)."""
    rotation = np.asarray(rotation)
    translation = np.asarray(translation).reshape(*rotation.shape[:-2], 3, 1)
    return -(np.swapaxes(rotation, -1, -2) @ translation)[..., 0]


def look_rotations(directions: np.ndarray) -> np.ndarray:
    """``cam_from_world`` rotations (M, 3, 3) looking along unit ``directions`` (M, 3), zero roll.

    The camera's image-up (-y) is as close to world +Z as the direction allows; looking straight
    up or down, image-up is world +Y.
    """
    z = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    up = np.broadcast_to(WORLD_UP, z.shape).copy()
    vertical = np.abs(z[:, 2]) > 1.0 - 1e-9
    up[vertical] = (0.0, 1.0, 0.0)
    image_up = up - np.sum(up * z, axis=1, keepdims=True) * z
    image_up /= np.linalg.norm(image_up, axis=1, keepdims=True)
    y = -image_up
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def poses(positions: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R (M, 3, 3), t (M, 3)) for cameras at ``positions`` (M, 3) in metres."""
    rotations = look_rotations(directions)
    translations = -np.einsum("mij,mj->mi", rotations, positions)
    return rotations, translations

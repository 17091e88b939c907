"""Headless, calibrated rendering of a scene with pybullet's TinyRenderer.

A :class:`Renderer` loads into one pybullet client (DIRECT): the target's render mesh
(``render.obj`` + ``texture.png`` of the scene folder, already in world coordinates) as a
visual-only body at the origin, and a ground plane at z = 0 with a procedural texture. It renders
RGB, a target mask and metric depth with exactly a given pinhole K and ``cam_from_world`` pose.

Conventions (shared/design.md): OpenCV camera frame (x right, y down, z forward),
``X_cam = R @ X_world + t``, pixel (0, 0) is the centre of the top-left pixel.

How K becomes a GL projection. TinyRenderer rasterises at *integer* window coordinates: image
pixel (i, j) (row j from the top) is the fragment at window (x, y) = (i, H - 1 - j), not at the
pixel centre (i + 0.5, H - 0.5 - j) that OpenGL uses. So instead of the textbook
``x_win = u + 0.5`` we build the matrix for ``x_win = u`` and ``y_win = H - 1 - v``::

    ndc_x = 2 u / W - 1,   ndc_y = 2 (H - 1 - v) / H - 1,

which holds for any principal point (cx, cy) and fx != fy. ``tests/fly/test_render.py`` checks it
with rendered markers (sub-pixel centroids within 0.5 px, mean <= 0.2 px).

Depth. TinyRenderer's depth buffer d is OpenGL-like in [0, 1]; metric depth along the optical
axis is ``Z = f n / (f - (f - n) d)`` (near n, far f). Near and far come from the scene:
``near = NEAR_FRACTION x diagonal`` (1 % of the diagonal: 2.4 cm for a 2.4 m statue; cameras
keep a safety margin of ~0.4 m from the target, and the ground is as close only when the camera
is 2.4 cm above it), ``far = 2 x ground size`` (every point of the ground from anywhere above
it). With a float32 buffer the depth error is about ``Z^2 / n x 6e-8``: 0.06 mm at 5 m, 9 mm at
60 m for the statue (under 1 mm per metre of range up to ~400 x near).

Ground. Nested square levels centred under the target, each its own body with its own texture:
level 0 is ``GROUND_LEVEL0 x diagonal`` across, each next level ``GROUND_RATIO`` times larger,
the last one ``ground_size_m`` (default ``GROUND_DIAGONALS x diagonal``). Each level is a grid
of about ``GRID`` x ``GRID`` cells (minus the hole of the level inside it, whose edges are grid
lines, so the levels meet edge to edge) whose UVs map the level's
square once onto its texture, so the texel size grows with the distance from the target (level
0: diagonal / 1000 near the target) and no texture repeats. The texture is multi-octave value
noise (seeded, deterministic) with strong contrast and some colour, so SIFT finds features on
the ground as on the target.

Background. TinyRenderer's background is white; pixels where nothing was drawn (segmentation
-1) are painted with a sky colour: a gradient by the elevation of the pixel's viewing ray
(pale at the horizon, blue at the zenith), and a hazy ground colour below the horizon beyond the
ground's edge. Depth there is inf and the mask False.

Lighting. A fixed sun (direction ``LIGHT_DIRECTION`` towards the light, world frame), ambient
0.6, diffuse 0.4, no specular (a view-dependent highlight would change a surface's appearance
between views) and no shadow map (TinyRenderer's shadow map depends on the view; the
appearance of a point should not).

Distortion. With (k1, k2), the image follows OpenCV's radial model
``x_d = x (1 + k1 r^2 + k2 r^4)`` (normalised coordinates): an ideal image is rendered large
enough to cover every undistorted location, and for each distorted output pixel the ideal image
is sampled (bilinear for RGB, nearest for mask and depth) at its undistorted location, found by
Newton's method on the radius (``cv2.remap`` with initUndistortRectifyMap-style maps).
"""

from __future__ import annotations

import functools
import logging
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pybullet

from vpsim.core.camera import Intrinsics
from vpsim.scene.stage import Scene

log = logging.getLogger(__name__)

NEAR_FRACTION = 1e-2  # near plane = this x scene diagonal
GROUND_DIAGONALS = 64.0  # default ground size (side of the square) = this x scene diagonal
GROUND_LEVEL0 = 4.0  # side of the finest ground level = this x scene diagonal
GROUND_RATIO = 4.0  # each ground level is this many times larger than the one inside it
GRID = 8  # cells per side of each ground level (a ring: 3 / 8 of them on each side of its hole)
GROUND_TEXTURE_SIZE = (4096, 2048)  # texels per side: level 0, other levels
LIGHT_DIRECTION = (0.35, -0.45, 0.82)  # towards the sun, world frame
LIGHT_AMBIENT = 0.6
LIGHT_DIFFUSE = 0.4
SKY_ZENITH = np.array([95.0, 140.0, 205.0], dtype=np.float32)
SKY_HORIZON = np.array([205.0, 218.0, 232.0], dtype=np.float32)
HAZE = np.array([150.0, 152.0, 146.0], dtype=np.float32)
MAX_IDEAL_SCALE = 3.0  # the undistorted render is at most this many times the output per side


@dataclass
class Frame:
    """One rendered view.

    rgb (H, W, 3) uint8; mask (H, W) bool, True where the target is (segmentation buffer);
    depth_m (H, W) float32 metric depth along the optical axis (inf on background / sky).
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth_m: np.ndarray


# --------------------------------------------------------------------------------------------
# camera matrices


def projection_matrix(intrinsics: Intrinsics, near: float, far: float) -> list[float]:
    """GL projection (column-major, 16 floats) for pybullet's TinyRenderer from pinhole K.

    Maps an OpenCV point (u, v) to TinyRenderer's window (u, H - 1 - v) (see the module
    docstring): any cx, cy, fx != fy.
    """
    w, h = float(intrinsics.width), float(intrinsics.height)
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * fx / w
    p[0, 2] = 1.0 - 2.0 * cx / w
    p[1, 1] = 2.0 * fy / h
    p[1, 2] = 2.0 * (cy + 1.0) / h - 1.0
    p[2, 2] = -(far + near) / (far - near)
    p[2, 3] = -2.0 * far * near / (far - near)
    p[3, 2] = -1.0
    return [float(x) for x in p.flatten(order="F")]


def view_matrix(rotation: np.ndarray, translation: np.ndarray) -> list[float]:
    """GL view matrix (column-major, 16 floats) from ``cam_from_world`` (R, t), OpenCV frame.

    The GL camera looks down -z with y up: the OpenCV frame with y and z negated.
    """
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    m = np.diag([1.0, -1.0, -1.0, 1.0]) @ m
    return [float(x) for x in m.flatten(order="F")]


def depth_to_metric(depth_buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric depth (float32) along the optical axis from TinyRenderer's buffer in [0, 1]."""
    d = np.asarray(depth_buffer, dtype=np.float64)
    return (far * near / (far - (far - near) * d)).astype(np.float32)


def undistort_radius(r_d: np.ndarray, k1: float, k2: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted radius (normalised) of distorted radii ``r_d``, and whether one exists.

    Solves r (1 + k1 r^2 + k2 r^4) = r_d by Newton's method on the increasing branch from 0.
    """
    r_d = np.asarray(r_d, dtype=np.float64)
    r = r_d.copy()
    for _ in range(30):
        r2 = r * r
        g = r * (1.0 + k1 * r2 + k2 * r2 * r2) - r_d
        dg = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
        r = np.clip(r - g / np.where(np.abs(dg) > 1e-6, dg, 1e-6), 0.0, 10.0)
    r2 = r * r
    residual = np.abs(r * (1.0 + k1 * r2 + k2 * r2 * r2) - r_d)
    # valid: converged, and still on the monotonic branch (the model folds back beyond it)
    monotonic = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 > 0.0
    return r, (residual < 1e-9 * np.maximum(1.0, r_d)) & monotonic


@functools.lru_cache(maxsize=8)
def _distortion_maps(intrinsics: Intrinsics, k1: float, k2: float):
    """For each distorted output pixel, its undistorted location in an enlarged ideal image.

    Returns (ideal intrinsics, map_x, map_y float32 (H, W), valid (H, W) bool).
    """
    w, h = intrinsics.width, intrinsics.height
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    r_d = np.hypot(x, y)
    r_u, valid = undistort_radius(r_d, k1, k2)
    scale = np.where(r_d > 0, r_u / np.where(r_d > 0, r_d, 1.0), 1.0)
    ui = intrinsics.fx * x * scale + intrinsics.cx
    vi = intrinsics.fy * y * scale + intrinsics.cy
    # the ideal image: the output's K shifted to cover every valid undistorted location
    lo_u = max(math.floor(float(ui[valid].min())) - 2, -int(w * (MAX_IDEAL_SCALE - 1) / 2))
    hi_u = min(math.ceil(float(ui[valid].max())) + 2, w - 1 + int(w * (MAX_IDEAL_SCALE - 1) / 2))
    lo_v = max(math.floor(float(vi[valid].min())) - 2, -int(h * (MAX_IDEAL_SCALE - 1) / 2))
    hi_v = min(math.ceil(float(vi[valid].max())) + 2, h - 1 + int(h * (MAX_IDEAL_SCALE - 1) / 2))
    lo_u, lo_v = min(lo_u, 0), min(lo_v, 0)
    hi_u, hi_v = max(hi_u, w - 1), max(hi_v, h - 1)
    ideal = Intrinsics(hi_u - lo_u + 1, hi_v - lo_v + 1, intrinsics.fx, intrinsics.fy,
                       intrinsics.cx - lo_u, intrinsics.cy - lo_v)
    map_x = (ui - lo_u).astype(np.float32)
    map_y = (vi - lo_v).astype(np.float32)
    valid &= (map_x >= 0) & (map_x <= ideal.width - 1) & (map_y >= 0) & (map_y <= ideal.height - 1)
    map_x[~valid] = -10.0
    map_y[~valid] = -10.0
    return ideal, map_x, map_y, valid


@functools.lru_cache(maxsize=8)
def pixel_rays(intrinsics: Intrinsics, distortion: tuple[float, float] | None) -> np.ndarray:
    """The camera-frame ray (H, W, 3) float32 each output pixel was rendered along, scaled to
    z = 1: metric depth Z times it is the point the pixel shows. Without distortion pixel
    (u, v) is sampled at (u, v) itself; with (k1, k2), at the ideal pixel nearest its
    undistorted location (mask and depth are sampled there: nearest neighbour)."""
    if distortion is None or (distortion[0] == 0 and distortion[1] == 0):
        ideal = intrinsics
        v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width].astype(np.float64)
    else:
        ideal, map_x, map_y, _ = _distortion_maps(intrinsics, float(distortion[0]),
                                                  float(distortion[1]))
        u, v = np.rint(map_x).astype(np.float64), np.rint(map_y).astype(np.float64)
    rays = np.stack([(u - ideal.cx) / ideal.fx, (v - ideal.cy) / ideal.fy, np.ones_like(u)],
                    axis=-1).astype(np.float32)
    rays.setflags(write=False)
    return rays


# --------------------------------------------------------------------------------------------
# ground


def ground_texture(size: int, seed: int) -> np.ndarray:
    """A (size, size, 3) uint8 multi-octave value-noise texture, deterministic in the seed.

    Luminance: equal-weight octaves of uniform noise from cells of size / 256 texels down to 2
    texels, summed coarse to fine (upsample 2x, add the next octave); colour: two chroma
    channels of the coarse octaves. tanh for high contrast (like vpsim.scene.texture).
    """
    rng = np.random.default_rng(seed)

    def octaves(n_start: int, n_end: int) -> tuple[np.ndarray, int]:
        acc = rng.random((n_start, n_start), dtype=np.float32) - np.float32(0.5)
        count = 1
        n = n_start
        while n < n_end:
            n *= 2
            acc = cv2.resize(acc, (n, n), interpolation=cv2.INTER_LINEAR)
            acc += rng.random((n, n), dtype=np.float32) - np.float32(0.5)
            count += 1
        return acc, count

    start = max(2, size // 256)
    lum, n_lum = octaves(start, max(start, size // 2))
    lum = cv2.resize(lum, (size, size), interpolation=cv2.INTER_LINEAR)
    chroma = []
    for _ in range(2):
        c, n_c = octaves(start, max(start, size // 32))
        c = np.tanh(c / np.float32(0.29 * math.sqrt(n_c)))
        chroma.append(cv2.resize(c, (size, size), interpolation=cv2.INTER_LINEAR))
    y = np.tanh(lum * np.float32(1.4 / (0.25 * math.sqrt(n_lum))))
    y = np.float32(0.5) + np.float32(0.4) * y
    a, b = chroma
    # an earthy palette (grass / soil / gravel) around the luminance
    rgb = np.empty((size, size, 3), dtype=np.float32)
    rgb[..., 0] = y + np.float32(0.10) * a + np.float32(0.03)
    rgb[..., 1] = y + np.float32(0.07) * b + np.float32(0.02)
    rgb[..., 2] = y - np.float32(0.06) * a - np.float32(0.06)
    rgb *= np.float32(255.0)
    rgb += np.float32(0.5)
    np.clip(rgb, 0, 255, out=rgb)
    return rgb.astype(np.uint8)


def ground_levels(diagonal: float, ground_size: float) -> list[float]:
    """Sides (m) of the nested ground levels, finest first; the last one is ``ground_size``."""
    sides = [min(GROUND_LEVEL0 * diagonal, ground_size)]
    while sides[-1] * GROUND_RATIO < ground_size * (1.0 - 1e-9):
        sides.append(sides[-1] * GROUND_RATIO)
    if sides[-1] < ground_size:
        sides.append(ground_size)
    return sides


def _level_obj(side: float, hole: float, centre: np.ndarray) -> str:
    """OBJ text of one ground level: a square of ``side`` (m) without the central square
    ``hole`` (m, 0: none), as a grid of cells whose lines include the hole's edges (so the levels
    meet edge to edge, without gaps or overlaps); z = 0, normals +z, UVs mapping the square once
    onto the texture."""
    half, inner = side / 2.0, hole / 2.0
    if hole > 0:
        band = GRID * 3 // 8  # cells across the band between the hole and the outer edge
        edges = np.concatenate([np.linspace(-half, -inner, band + 1),
                                np.linspace(-inner, inner, 3)[1:-1],
                                np.linspace(inner, half, band + 1)])
    else:
        edges = np.linspace(-half, half, GRID + 1)
    n = len(edges)
    lines = ["# vpsim ground level", "vn 0 0 1"]
    for x in edges:
        for y in edges:
            lines.append(f"v {x + centre[0]:.9g} {y + centre[1]:.9g} 0")
            lines.append(f"vt {x / side + 0.5:.9g} {y / side + 0.5:.9g}")
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            mx, my = (edges[i] + edges[i + 1]) / 2.0, (edges[j] + edges[j + 1]) / 2.0
            if hole > 0 and abs(mx) < inner and abs(my) < inner:
                continue
            a = i * n + j + 1  # (x_i, y_j); OBJ indices are 1-based
            b = (i + 1) * n + j + 1  # (x_i+1, y_j)
            c = b + 1  # (x_i+1, y_j+1)
            d = a + 1  # (x_i, y_j+1)
            faces.append(f"f {a}/{a}/1 {b}/{b}/1 {c}/{c}/1")  # counter-clockwise from above
            faces.append(f"f {a}/{a}/1 {c}/{c}/1 {d}/{d}/1")
    return "\n".join(lines + faces) + "\n"


# --------------------------------------------------------------------------------------------
# the renderer


class Renderer:
    """Renders a scene in one pybullet client; everything it loads goes with ``close()``."""

    def __init__(self, client: int, scene: Scene, seed: int = 0,
                 ground_size_m: float | None = None) -> None:
        self.client = int(client)
        self.scene = scene
        bounds = np.asarray(scene.record.bounds or scene.target.bounds, dtype=np.float64)
        self.diagonal = float(scene.record.diagonal_m or np.linalg.norm(bounds[1] - bounds[0]))
        if not self.diagonal > 0:
            raise ValueError("the scene has a zero diagonal")
        if ground_size_m is not None and not ground_size_m > 0:
            raise ValueError(f"the ground size must be positive, not {ground_size_m}")
        self.ground_size = float(ground_size_m if ground_size_m is not None
                                 else GROUND_DIAGONALS * self.diagonal)
        self.near = NEAR_FRACTION * self.diagonal
        self.far = 2.0 * self.ground_size + float(bounds[1][2])
        self.light_direction = [float(x) for x in
                                np.asarray(LIGHT_DIRECTION) / np.linalg.norm(LIGHT_DIRECTION)]
        self._bodies: list[int] = []
        cid = self.client
        try:
            self.target_uid = self._load_target(scene)
            centre = np.array([(bounds[0][0] + bounds[1][0]) / 2.0,
                               (bounds[0][1] + bounds[1][1]) / 2.0])
            self.ground_uids = self._load_ground(centre, seed)
        except Exception:
            self.close()
            raise
        log.debug("renderer in client %d: target %d, ground %s, near %.3g m, far %.3g m",
                  cid, self.target_uid, self.ground_uids, self.near, self.far)

    # -- loading

    def _load_target(self, scene: Scene) -> int:
        cid = self.client
        render = scene.record.render
        obj = scene.directory / render.get("mesh", "render.obj")
        tex = scene.directory / render.get("texture", "texture.png")
        visual = pybullet.createVisualShape(
            pybullet.GEOM_MESH, fileName=str(obj), meshScale=[1.0, 1.0, 1.0],
            flags=pybullet.VISUAL_SHAPE_DOUBLE_SIDED, physicsClientId=cid)
        if visual < 0:
            raise RuntimeError(f"pybullet could not load the render mesh {obj}")
        uid = pybullet.createMultiBody(baseMass=0.0, baseVisualShapeIndex=visual,
                                       basePosition=[0, 0, 0], physicsClientId=cid)
        self._bodies.append(uid)
        if tex.is_file():
            texture_id = pybullet.loadTexture(str(tex), physicsClientId=cid)
            if texture_id < 0:
                raise RuntimeError(f"pybullet could not load the texture {tex}")
            pybullet.changeVisualShape(uid, -1, textureUniqueId=texture_id,
                                       rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
        return uid

    def _load_ground(self, centre: np.ndarray, seed: int) -> list[int]:
        cid = self.client
        sides = ground_levels(self.diagonal, self.ground_size)
        uids = []
        with tempfile.TemporaryDirectory(prefix="vpsim-ground-") as tmp:
            for k, side in enumerate(sides):
                hole = sides[k - 1] if k > 0 else 0.0
                obj = Path(tmp) / f"ground{k}.obj"
                obj.write_text(_level_obj(side, hole, centre), encoding="ascii")
                bmp = Path(tmp) / f"ground{k}.bmp"  # stb_image reads BMP fast
                size = GROUND_TEXTURE_SIZE[0] if k == 0 else GROUND_TEXTURE_SIZE[1]
                image = _cached_ground_texture(size, int(seed) * 1000 + k)
                cv2.imwrite(str(bmp), image[:, :, ::-1])
                visual = pybullet.createVisualShape(pybullet.GEOM_MESH, fileName=str(obj),
                                                    physicsClientId=cid)
                if visual < 0:
                    raise RuntimeError("pybullet could not load the ground mesh")
                uid = pybullet.createMultiBody(baseMass=0.0, baseVisualShapeIndex=visual,
                                               physicsClientId=cid)
                self._bodies.append(uid)
                texture_id = pybullet.loadTexture(str(bmp), physicsClientId=cid)
                if texture_id < 0:
                    raise RuntimeError("pybullet could not load the ground texture")
                pybullet.changeVisualShape(uid, -1, textureUniqueId=texture_id,
                                           rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
                uids.append(uid)
        return uids

    # -- rendering

    def render(self, intrinsics: Intrinsics, rotation: np.ndarray, translation: np.ndarray,
               distortion: tuple[float, float] | None = None) -> Frame:
        """Render with exactly this K and ``cam_from_world`` pose; optionally radially
        distorted (k1, k2), OpenCV model."""
        rotation = np.asarray(rotation, dtype=np.float64)
        translation = np.asarray(translation, dtype=np.float64)
        if distortion is None or (distortion[0] == 0 and distortion[1] == 0):
            rgb, seg, depth = self._render_ideal(intrinsics, rotation, translation)
            return Frame(rgb=rgb, mask=seg == self.target_uid, depth_m=depth)
        k1, k2 = float(distortion[0]), float(distortion[1])
        ideal, map_x, map_y, valid = _distortion_maps(intrinsics, k1, k2)
        rgb_i, seg_i, depth_i = self._render_ideal(ideal, rotation, translation)
        rgb = cv2.remap(rgb_i, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask_i = (seg_i == self.target_uid).astype(np.uint8)
        mask = cv2.remap(mask_i, map_x, map_y, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        depth = cv2.remap(depth_i, map_x, map_y, cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("inf"))
        rgb[~valid] = 0
        mask &= valid
        depth[~valid] = np.inf
        return Frame(rgb=rgb, mask=mask, depth_m=depth)

    def _render_ideal(self, intrinsics: Intrinsics, rotation: np.ndarray,
                      translation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w, h = int(intrinsics.width), int(intrinsics.height)
        _, _, rgba, depth_buffer, seg = pybullet.getCameraImage(
            w, h,
            viewMatrix=view_matrix(rotation, translation),
            projectionMatrix=projection_matrix(intrinsics, self.near, self.far),
            lightDirection=self.light_direction,
            lightColor=[1.0, 1.0, 1.0],
            lightAmbientCoeff=LIGHT_AMBIENT,
            lightDiffuseCoeff=LIGHT_DIFFUSE,
            lightSpecularCoeff=0.0,
            shadow=0,
            renderer=pybullet.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3])
        seg = np.asarray(seg, dtype=np.int32).reshape(h, w)
        depth = depth_to_metric(np.asarray(depth_buffer).reshape(h, w), self.near, self.far)
        background = seg < 0
        depth[background] = np.inf
        if background.any():
            rgb[background] = self._sky(intrinsics, rotation, np.nonzero(background))
        return rgb, seg, depth

    def _sky(self, intrinsics: Intrinsics, rotation: np.ndarray,
             pixels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Sky / haze colours (N, 3) uint8 of background pixels (rows, cols)."""
        rows, cols = pixels
        x = (cols.astype(np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
        y = (rows.astype(np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
        r = rotation.astype(np.float32)  # world z of the ray R^T (x, y, 1)
        dz = r[0, 2] * x + r[1, 2] * y + r[2, 2]
        elevation = dz / np.sqrt(x * x + y * y + 1.0)
        t = np.sqrt(np.clip(elevation, 0.0, 1.0))[:, None]
        colour = SKY_HORIZON * (1.0 - t) + SKY_ZENITH * t
        colour = np.where((elevation < 0)[:, None], HAZE, colour)
        return np.clip(colour + 0.5, 0, 255).astype(np.uint8)

    def close(self) -> None:
        """Remove the bodies this renderer loaded (the client stays)."""
        for uid in self._bodies:
            try:
                pybullet.removeBody(uid, physicsClientId=self.client)
            except pybullet.error:  # the client is gone already
                pass
        self._bodies = []


@functools.lru_cache(maxsize=4)
def _cached_ground_texture(size: int, seed: int) -> np.ndarray:
    image = ground_texture(size, seed)
    image.setflags(write=False)
    return image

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

Lighting. A :class:`Light`: a sun direction (unit vector towards the sun, world frame ENU;
``vpsim.fly.sim.sun`` makes it from an azimuth and elevation or from a place and a UTC time
through pvlib), an ambient and a diffuse coefficient, a specular one and whether the target casts
shadows. TinyRenderer shades each fragment ``c (ambient + diffuse max(0, n.s) + specular
max(0, r_z)^2)`` (texel colour c, the face's normal n: the render meshes carry no normals, so
pybullet gives every triangle its winding normal; r = 2 (n.s) n - s, whose world z stands in
for the view direction, so even this term is the same from every view), truncated to an
integer. The default ``Light()`` is the fixed sun of before, bit for bit: ``LIGHT_DIRECTION``,
ambient 0.6, diffuse 0.4, no specular, no shadows. A sun at or below the horizon
(``direction[2] <= 0``, or ``Light.from_sun`` of a sun below it) lights the scene by the sky
alone: ambient only, no direct light, no shadows.

Shadows (``Light.shadows``). TinyRenderer's own shadow map (``shadow=1``) runs headless in
DIRECT mode (at about +40 % frame time) but is not usable here: it renders depth from a *point*
light at ``lightDirection x lightDistance`` (pybullet's default 2 m) looking at the world
origin, through the camera's own projection matrix and image size (field of view, principal
point, resolution: the same ground point is shadowed or not depending on the camera's K; for
one K it does not depend on the pose), clamps points outside that frustum to its edge, tests
depth with a fixed 0.05 bias, and a shadowed fragment keeps 80 % of its direct light (``0.8 +
0.2 lit``: a 2 m box's shadow darkens the ground by 6 %). Measured with that box: at 2 m the
shadow covers a third of a top-down view, at 10 m it is a perspective-widened outline (views
with one K agree to 0.1 % of the ground cells, another K changes 5 to 10 % of the shadow's),
from 30 m on acne stripes cover the whole ground.

So the renderer casts its own shadows, per pixel: the world point each lit target or ground
pixel shows (ground: where its viewing ray meets z = 0; target: the first hit of its viewing
ray on the render mesh, Embree, whose face gives the normal) casts a ray towards the sun
against the render mesh, from ``SHADOW_OFFSET`` x diagonal off the surface along the face
normal (no self-shadowing acne); only the ground inside the shadow of the target's bounding
box is tested. A pixel whose ray hits is set to the ambient level, ``floor(ambient c)``, c
recovered from the lit pixel and its normal's shading factor (within one level of an
ambient-only render; a channel TinyRenderer clipped at 255 comes out darker). The target
shadows itself and the ground; the ground shadows nothing (the sun is above it); other bodies
in the client neither cast nor receive shadows. Whether a world point is in shadow depends on
the point alone, not on the view or the camera. With distortion the ideal image is shadowed,
then resampled. Cost: about 50 to 150 ms per 1000 x 667 frame (a sun low enough for the
shadow to fill the view: the most), on top of TinyRenderer's 200 ms.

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
import trimesh

from vpsim.core.camera import Intrinsics
from vpsim.core.raycast import RayCaster
from vpsim.fly.sim.sensor import linear_to_srgb8, srgb_to_linear
from vpsim.fly.sim.sun import Sun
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
SHADOW_OFFSET = 1e-4  # a shadow ray starts this x diagonal off the surface, along its normal
SKY_ZENITH = np.array([95.0, 140.0, 205.0], dtype=np.float32)
SKY_HORIZON = np.array([205.0, 218.0, 232.0], dtype=np.float32)
HAZE = np.array([150.0, 152.0, 146.0], dtype=np.float32)
MAX_IDEAL_SCALE = 3.0  # the undistorted render is at most this many times the output per side


@dataclass(frozen=True)
class Light:
    """The light of a render (module docstring, Lighting): ``direction`` towards the sun (world
    frame, normalised here), TinyRenderer's ambient, diffuse and specular coefficients, and
    whether the target casts shadows (on itself and on the ground). ``Light()`` is the fixed sun
    of before, bit for bit."""

    direction: tuple[float, float, float] = LIGHT_DIRECTION
    ambient: float = LIGHT_AMBIENT
    diffuse: float = LIGHT_DIFFUSE
    specular: float = 0.0
    shadows: bool = False

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"the light direction must be a non-zero 3-vector, not "
                             f"{self.direction}")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / np.linalg.norm(d)))
        for name in ("ambient", "diffuse", "specular"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"the light's {name} coefficient must be >= 0, not {value}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "shadows", bool(self.shadows))

    @classmethod
    def from_sun(cls, sun: Sun, ambient: float = LIGHT_AMBIENT, diffuse: float = LIGHT_DIFFUSE,
                 shadows: bool = True) -> Light:
        """The light of this sun; below the horizon, the sky's alone (ambient, no direct light,
        no shadows)."""
        if sun.below_horizon:
            return cls(tuple(sun.direction), ambient, 0.0, 0.0, False)
        return cls(tuple(sun.direction), ambient, diffuse, 0.0, shadows)

    @property
    def direct(self) -> bool:
        """Whether the sun lights the scene directly: above the horizon, with a direct term."""
        return self.direction[2] > 0 and (self.diffuse > 0 or self.specular > 0)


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


def contrast_scaled(image: np.ndarray, contrast: float) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with every texel's deviation from the image's mean colour
    multiplied by ``contrast`` (in linear light, so that the luminance contrast scales by
    it before clipping): a weathered, low-contrast version of a surface."""
    linear = srgb_to_linear(image)
    mean = linear.reshape(-1, 3).mean(axis=0)
    return linear_to_srgb8(mean + contrast * (linear - mean))


class Renderer:
    """Renders a scene in one pybullet client; everything it loads goes with ``close()``.

    ``light``: the :class:`Light` of its renders (default ``Light()``, the fixed sun of
    before); :attr:`light` may be replaced between renders. ``surface_contrast`` multiplies
    the target texture's deviation from its mean colour (1: the scene's texture as it is;
    :func:`contrast_scaled`)."""

    def __init__(self, client: int, scene: Scene, seed: int = 0,
                 ground_size_m: float | None = None, light: Light | None = None,
                 surface_contrast: float = 1.0) -> None:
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
        self.light = light if light is not None else Light()
        self.surface_contrast = float(surface_contrast)
        self._caster: tuple[RayCaster, np.ndarray, np.ndarray] | None = None  # on first use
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

    @property
    def light(self) -> Light:
        """The light of the next renders; it may be replaced between renders."""
        return self._light

    @light.setter
    def light(self, light: Light) -> None:
        if not isinstance(light, Light):
            raise TypeError(f"the renderer's light must be a Light, not {type(light).__name__}")
        if light.direction[2] <= 0 and (light.diffuse > 0 or light.specular > 0):
            log.warning("the light comes from below the horizon (direction %s): the scene is lit "
                        "by the sky alone (ambient only)", light.direction)
        self._light = light

    @property
    def light_direction(self) -> list[float]:
        """The unit direction towards the sun (world frame) given to TinyRenderer."""
        return list(self._light.direction)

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
            with tempfile.TemporaryDirectory(prefix="vpsim-texture-") as tmp:
                if self.surface_contrast != 1.0:
                    image = cv2.imread(str(tex), cv2.IMREAD_COLOR)
                    if image is None:
                        raise RuntimeError(f"cannot read the texture {tex}")
                    tex = Path(tmp) / "texture.png"
                    cv2.imwrite(str(tex), contrast_scaled(image, self.surface_contrast))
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
        light = self.light
        direct = light.direct  # else: the sky's light alone
        _, _, rgba, depth_buffer, seg = pybullet.getCameraImage(
            w, h,
            viewMatrix=view_matrix(rotation, translation),
            projectionMatrix=projection_matrix(intrinsics, self.near, self.far),
            lightDirection=self.light_direction,
            lightColor=[1.0, 1.0, 1.0],
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse if direct else 0.0,
            lightSpecularCoeff=light.specular if direct else 0.0,
            shadow=0,  # TinyRenderer's shadow map is not used (module docstring, Shadows)
            renderer=pybullet.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3])
        seg = np.asarray(seg, dtype=np.int32).reshape(h, w)
        depth = depth_to_metric(np.asarray(depth_buffer).reshape(h, w), self.near, self.far)
        background = seg < 0
        depth[background] = np.inf
        if direct and light.shadows:
            self._cast_shadows(rgb, seg, intrinsics, rotation, translation)
        if background.any():
            rgb[background] = self._sky(intrinsics, rotation, np.nonzero(background))
        return rgb, seg, depth

    # -- shadows

    def _shadow_caster(self) -> tuple[RayCaster, np.ndarray, np.ndarray]:
        """The render mesh as Embree sees it, its triangles' unit winding normals (F, 3) (the
        normals TinyRenderer shades them with: the render OBJ has no ``vn``) and its bounds
        (2, 3)."""
        if self._caster is None:
            obj = self.scene.directory / self.scene.record.render.get("mesh", "render.obj")
            mesh = trimesh.load(obj, process=False, force="mesh", skip_materials=True)
            triangles = np.asarray(mesh.triangles, dtype=np.float64)
            normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = np.where(length > 0, normals / np.where(length > 0, length, 1.0), 0.0)
            bounds = np.array([triangles.min(axis=(0, 1)), triangles.max(axis=(0, 1))])
            self._caster = (RayCaster(triangles), normals, bounds)
        return self._caster

    def _cast_shadows(self, rgb: np.ndarray, seg: np.ndarray, intrinsics: Intrinsics,
                      rotation: np.ndarray, translation: np.ndarray) -> None:
        """Set the target and ground pixels the target hides from the sun to the ambient level,
        in place (module docstring, Shadows)."""
        caster, face_normals, bounds = self._shadow_caster()
        sun = np.asarray(self.light.direction, dtype=np.float64)
        centre = -rotation.T @ translation
        rays = pixel_rays(intrinsics, None).reshape(-1, 3)
        flat_rgb = rgb.reshape(-1, 3)
        seg = seg.reshape(-1)
        # the ground: where each viewing ray meets z = 0 (exact; the ground casts no shadow),
        # within the shadow of the target's bounds (conservative); it faces the sun (s_z > 0)
        lo, hi = _shadow_extent(bounds, sun)
        r0, r1, c0, c1 = _image_window(intrinsics, rotation, translation, lo, hi, self.near)
        window = seg.reshape(rgb.shape[:2])[r0:r1, c0:c1]
        rr, cc = np.nonzero(np.isin(window, self.ground_uids))
        pixels = (rr + r0) * rgb.shape[1] + (cc + c0)
        d = _to_world(rotation, rays[pixels])
        down = d[:, 2] < 0
        pixels, d = pixels[down], d[down]
        points = centre + d * (-centre[2] / d[:, 2])[:, None]
        near = ((points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0]) & (points[:, 1] >= lo[1])
                & (points[:, 1] <= hi[1]))
        pixels, points = pixels[near], points[near]
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), points.shape)
        hidden = self._sun_hidden(caster, points, up, sun)
        self._to_ambient(flat_rgb, pixels[hidden], up[hidden], sun)
        # the target: the first hit of each viewing ray on the render mesh, and its face
        pixels = np.flatnonzero(seg == self.target_uid)
        d = _to_world(rotation, rays[pixels])
        distance, face = caster.first_hit(np.broadcast_to(centre, d.shape), d)
        hit = face >= 0
        pixels, d, distance, face = pixels[hit], d[hit], distance[hit], face[hit]
        points = centre + d * distance[:, None].astype(np.float64)  # d is not unit: t, not m
        normals = face_normals[face]
        hidden = self._sun_hidden(caster, points, normals, sun)
        self._to_ambient(flat_rgb, pixels[hidden], normals[hidden], sun)

    def _sun_hidden(self, caster: RayCaster, points: np.ndarray, normals: np.ndarray,
                    sun: np.ndarray) -> np.ndarray:
        """(N,) bool: the surface point (N, 3) with this normal (N, 3) is lit by the sun (faces
        it) and the render mesh hides the sun from it."""
        facing = normals @ sun > 0
        origins = points[facing] + (SHADOW_OFFSET * self.diagonal) * normals[facing]
        distance, _ = caster.first_hit(origins, np.broadcast_to(sun, origins.shape))
        hidden = np.zeros(len(points), dtype=bool)
        hidden[np.flatnonzero(facing)[np.isfinite(distance)]] = True
        return hidden

    def _to_ambient(self, flat_rgb: np.ndarray, pixels: np.ndarray, normals: np.ndarray,
                    sun: np.ndarray) -> None:
        """Pixels (flat indices) of surfaces with these normals lit by the sun, in place: from
        TinyRenderer's ``floor(c f)`` (f its shading factor) to ``floor(ambient c)``."""
        light = self.light
        ns = normals @ sun
        reflected_z = 2.0 * ns * normals[:, 2] - sun[2]
        factor = (light.ambient + light.diffuse * np.maximum(ns, 0.0)
                  + light.specular * np.maximum(reflected_z, 0.0) ** 2)
        texel = (flat_rgb[pixels] + np.float64(0.5)) / factor[:, None]  # mid of floor(c f)'s c
        flat_rgb[pixels] = np.clip(np.floor(light.ambient * texel), 0, 255).astype(np.uint8)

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


def _shadow_extent(bounds: np.ndarray, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) rectangle (lo, hi) on the ground holding the shadow of a box ``bounds``
    (2, 3) lit from ``sun`` (s_z > 0), and the box's own footprint."""
    corners = np.array([[x, y, z] for x in bounds[:, 0] for y in bounds[:, 1]
                        for z in bounds[:, 2]])
    shadow = corners[:, :2] - (corners[:, 2] / sun[2])[:, None] * sun[:2]
    return (np.minimum(shadow.min(axis=0), bounds[0, :2]),
            np.maximum(shadow.max(axis=0), bounds[1, :2]))


def _image_window(intrinsics: Intrinsics, rotation: np.ndarray, translation: np.ndarray,
                  lo: np.ndarray, hi: np.ndarray, near: float) -> tuple[int, int, int, int]:
    """Rows r0:r1 and columns c0:c1 of the image holding the ground rectangle (lo, hi) at
    z = 0: the bounding box of its corners' projections (with a pixel's margin), or the whole
    image when a corner is not in front of the camera."""
    w, h = int(intrinsics.width), int(intrinsics.height)
    corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    cam = (rotation @ corners.T).T + translation
    if not (cam[:, 2] > near).all():
        return 0, h, 0, w
    u = intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy
    c0, c1 = max(0, math.floor(u.min()) - 1), min(w, math.ceil(u.max()) + 2)
    r0, r1 = max(0, math.floor(v.min()) - 1), min(h, math.ceil(v.max()) + 2)
    return r0, max(r0, r1), c0, max(c0, c1)


def _to_world(rotation: np.ndarray, camera_vectors: np.ndarray) -> np.ndarray:
    """World-frame vectors (N, 3) float64 ``R^T v`` of camera-frame ones (N, 3) (as R @ v.T:
    an (N, 3) @ (3, 3) product is several times slower)."""
    return (rotation.T @ np.asarray(camera_vectors, dtype=np.float64).T).T


@functools.lru_cache(maxsize=4)
def _cached_ground_texture(size: int, seed: int) -> np.ndarray:
    image = ground_texture(size, seed)
    image.setflags(write=False)
    return image

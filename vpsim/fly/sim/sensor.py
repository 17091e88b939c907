"""Camera and sensor effects on rendered images (issue 15): pure numpy + OpenCV.

:func:`apply_camera` turns a renderer image (sRGB uint8 RGB, (H, W, 3)) into what a camera would
write, in this order: sRGB -> linear, vignetting, exposure gain, motion blur, rolling shutter,
sensor noise, clip to [0, 1] (highlights above 1 and shadows below 0), linear -> sRGB uint8.
With :class:`CameraEffects`' defaults every step is off and the input comes back bit for bit.
JPEG compression (:func:`jpeg_bytes`, :func:`jpeg_decode`) is how the image is then written.

Conventions (shared/design.md): OpenCV camera frame (x right, y down, z forward), pixel (0, 0)
the centre of the top-left pixel, K (3, 3) upper triangular with last row (0, 0, 1). Depth maps
are metric z along the optical axis, (H, W), inf where there is sky.

Camera motion. The camera moves with linear velocity v (m/s) and angular velocity w (rad/s),
both in its own frame at the frame time t = 0; the scene is static. At time t the camera centre
is ``v t`` and its axes are ``R(w t)`` (Rodrigues) in the frame-0 camera frame, so a point
``X_t`` in the camera frame at time t is ``X_0 = R(w t) X_t + v t`` at t = 0 (to first order the
classic optical-flow equations of a rigid twist). Effects are backward warps (``cv2.remap``):
the output pixel p at time t shows the point of the frame-0 image at the projection of
``R(w t) K^-1 p / Z + v t``, homogeneously ``R(w t) K^-1 p + v t / Z``, with Z the depth map at
p (exact for motion parallel to a fronto-parallel plane; first order otherwise). Sky pixels
(1 / Z = 0) move only with the rotation.

Motion blur averages that warp at sub-exposure times t in [-T/2, T/2] (the midpoints of equal
intervals; as many samples as the longest blur in pixels, plus one, at most
``MAX_BLUR_SAMPLES``). A rolling shutter exposes row r at ``t = (r - (H - 1) / 2) row_time``
(the centre row at the frame time) and warps each row to it.

Noise (Poisson-Gaussian). A linear value ``s`` is ``s / g`` electrons, with
``g = (iso / base_iso) / full_well_e`` linear units per electron (at the base ISO a value 1 fills
the well). Shot noise is Poisson in the electrons, read noise Gaussian (``read_noise_e``), so
the noisy value has variance ``g s + (g read_noise_e)^2``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

log = logging.getLogger(__name__)

MID_GREY = 0.18  # auto exposure target: metered linear luminance
AUTO_GAIN_LIMITS = (2.0**-8, 2.0**8)  # the auto exposure gain stays within these
CENTRE_SIGMA = 0.25  # centre-weighted metering: Gaussian sigma, fraction of the image diagonal
MAX_BLUR_SAMPLES = 64  # motion blur: sub-exposure images averaged, at most
LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)  # linear RGB -> luminance (sRGB)
JPEG_QUALITY_RANGE = (1, 100)

_MIN_Z = 1e-6  # a warped ray's z is kept above this (a point passed by the camera in the exposure)


def _srgb_decode(srgb: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding: sRGB values in [0, 1] -> linear, same dtype."""
    power = ((np.maximum(srgb, 0.04045) + 0.055) / 1.055) ** 2.4
    return np.where(srgb <= 0.04045, srgb / 12.92, power)


_SRGB8_TO_LINEAR = _srgb_decode(np.arange(256) / 255.0).astype(np.float32)


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB -> linear light, any shape: uint8 (0..255) or float in [0, 1] -> float32."""
    srgb = np.asarray(srgb)
    if srgb.dtype == np.uint8:
        return _SRGB8_TO_LINEAR[srgb]
    return _srgb_decode(srgb.astype(np.float32))


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear light -> sRGB (IEC 61966-2-1), any shape: clipped to [0, 1] first; float32."""
    c = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    power = np.float32(1.055) * c ** np.float32(1 / 2.4) - np.float32(0.055)
    return np.where(c <= 0.0031308, np.float32(12.92) * c, power)


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear light -> sRGB uint8 (0..255), values clipped to [0, 1]; any shape."""
    return np.rint(linear_to_srgb(linear) * np.float32(255.0)).astype(np.uint8)


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.allclose(K[2], (0.0, 0.0, 1.0)) or K[1, 0] != 0.0:
        raise ValueError(f"K must be a (3, 3) upper triangular intrinsics matrix, got {K!r}")
    return K


def _rays(K: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coordinates (x, y) of every pixel centre, each (H, W) float32: K^-1 (u, v, 1)."""
    k_inv = np.linalg.inv(_check_intrinsics(K))
    u = np.arange(shape[1], dtype=np.float64)[None, :]
    v = np.arange(shape[0], dtype=np.float64)[:, None]
    x = k_inv[0, 0] * u + k_inv[0, 1] * v + k_inv[0, 2]
    y = np.broadcast_to(k_inv[1, 1] * v + k_inv[1, 2], shape)
    return x.astype(np.float32), y.astype(np.float32)


def _scale(image: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """image (H, W) or (H, W, C) times a per-pixel factor (H, W)."""
    return image * (factor[..., None] if image.ndim == 3 else factor)


def vignetting(linear: np.ndarray, K: np.ndarray, strength: float) -> np.ndarray:
    """Natural vignetting: linear (H, W[, C]) times ``1 - strength (1 - cos^4 theta)``, theta the
    pixel's off-axis angle; strength in [0, 1] (0: none, 1: the full cos^4 law). float32."""
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"vignetting strength must be in [0, 1] (got {strength!r})")
    x, y = _rays(K, linear.shape[:2])
    cos4 = 1.0 / (1.0 + x * x + y * y) ** 2
    return _scale(linear, 1.0 - np.float32(strength) * (1.0 - cos4)).astype(np.float32)


def luminance(linear: np.ndarray) -> np.ndarray:
    """Linear luminance (H, W): Rec. 709 weights of linear RGB (H, W, 3); (H, W) passes through."""
    return linear @ LUMA if linear.ndim == 3 else linear


def metered_luminance(linear: np.ndarray, metering: Literal["mean", "centre"] = "mean"
                      ) -> float:
    """The exposure meter's reading of linear (H, W[, 3]): mean linear luminance ("mean"), or its
    Gaussian-weighted mean about the image centre, sigma ``CENTRE_SIGMA`` x diagonal ("centre")."""
    lum = luminance(linear).astype(np.float64)
    if metering == "mean":
        return float(lum.mean())
    if metering != "centre":
        raise ValueError(f"metering must be 'mean' or 'centre' (got {metering!r})")
    h, w = lum.shape
    sigma = CENTRE_SIGMA * math.hypot(h, w)
    gy = np.exp(-0.5 * ((np.arange(h) - (h - 1) / 2) / sigma) ** 2)
    gx = np.exp(-0.5 * ((np.arange(w) - (w - 1) / 2) / sigma) ** 2)
    return float(gy @ lum @ gx / (gy.sum() * gx.sum()))


def exposure_gain(linear: np.ndarray, mode: Literal["fixed", "auto"] = "fixed", ev: float = 0.0,
                  metering: Literal["mean", "centre"] = "mean") -> float:
    """The gain on linear values (H, W[, 3]): ``2^ev`` ("fixed"), or ("auto") the gain bringing
    the metered luminance to ``MID_GREY`` (within ``AUTO_GAIN_LIMITS``) times ``2^ev``."""
    if mode == "fixed":
        return 2.0**ev
    if mode != "auto":
        raise ValueError(f"exposure must be 'fixed' or 'auto' (got {mode!r})")
    metered = metered_luminance(linear, metering)
    lo, hi = AUTO_GAIN_LIMITS
    auto = MID_GREY / metered if metered > 0 else math.inf
    if not lo <= auto <= hi:
        log.info("auto exposure: metered luminance %.3g needs gain %.3g, limited to [%g, %g]",
                 metered, auto, lo, hi)
    return float(np.clip(auto, lo, hi)) * 2.0**ev


@dataclass(frozen=True)
class CameraMotion:
    """The camera's true motion at the frame time, in its own (OpenCV) frame.

    velocity_cam: (3,) m/s; angular_velocity_cam: (3,) rad/s (x right, y down, z forward)."""

    velocity_cam: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_velocity_cam: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("velocity_cam", "angular_velocity_cam"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(f"CameraMotion.{name} must be 3 finite numbers (got {value!r})")
            object.__setattr__(self, name, tuple(float(c) for c in value))

    @property
    def still(self) -> bool:
        """True when the camera neither moves nor turns."""
        return not any(self.velocity_cam) and not any(self.angular_velocity_cam)


@dataclass(frozen=True)
class _Grid:
    """A depth map's pixels: normalised coordinates x, y and inverse depth inv_z (0: sky), each
    (H, W) float32, and K (3, 3)."""

    x: np.ndarray
    y: np.ndarray
    inv_z: np.ndarray
    K: np.ndarray


def _grid(depth: np.ndarray, K: np.ndarray, image_shape: tuple[int, ...]) -> _Grid:
    """The grid of depth (H, W) m for an image of image_shape (H, W[, C])."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2 or depth.shape != tuple(image_shape[:2]):
        raise ValueError(f"depth must be an (H, W) map of the image's size {image_shape[:2]} "
                         f"(got shape {depth.shape})")
    x, y = _rays(K, depth.shape)
    valid = np.isfinite(depth) & (depth > 0)
    inv_z = np.divide(np.float32(1.0), depth, out=np.zeros_like(depth), where=valid)
    return _Grid(x, y, inv_z, _check_intrinsics(K))


def _rotations(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (N, 3) rad -> rotation matrices (N, 3, 3)."""
    theta = np.linalg.norm(rotvec, axis=1)[:, None, None]
    a = np.sinc(theta / np.pi)  # sin(theta) / theta
    b = 0.5 * np.sinc(theta / (2 * np.pi)) ** 2  # (1 - cos(theta)) / theta^2
    r = np.zeros((len(rotvec), 3, 3))
    r[:, 0, 1], r[:, 0, 2], r[:, 1, 2] = -rotvec[:, 2], rotvec[:, 1], -rotvec[:, 0]
    r -= r.transpose(0, 2, 1)
    return np.eye(3) + a * r + b * (r @ r)


def _source_maps(grid: _Grid, motion: CameraMotion, t: float | np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where (map_x, map_y, (H, W) float32 px) the frame-0 image shows what pixel p sees at time t
    (s): one time, or one per row (H,). The pixel is ``K [R(w t) | v t] (x, y, 1, 1 / Z)``."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    rot = _rotations(t[:, None] * np.asarray(motion.angular_velocity_cam))
    shift = t[:, None, None] * np.asarray(motion.velocity_cam)[None, :, None]
    # (N, 3, 4, 1): each entry broadcasts over a row (N = H) or the whole image (N = 1); written
    # out elementwise, not as a matrix product (a threaded BLAS would fight cv2.remap's threads)
    proj = (grid.K @ np.concatenate((rot, shift), axis=2)).astype(np.float32)[..., None]
    u, v, z = (proj[:, i, 0] * grid.x + proj[:, i, 1] * grid.y + proj[:, i, 2]
               + proj[:, i, 3] * grid.inv_z for i in range(3))
    inv = np.reciprocal(np.maximum(z, np.float32(_MIN_Z)))
    return u * inv, v * inv


def _remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _blur_extent(grid: _Grid, motion: CameraMotion, shutter_s: float) -> float:
    start = _source_maps(grid, motion, -shutter_s / 2)
    end = _source_maps(grid, motion, shutter_s / 2)
    return float(np.max(np.hypot(end[0] - start[0], end[1] - start[1])))


def _blur_samples(extent_px: float) -> int:
    samples = math.ceil(extent_px) + 1
    if samples > MAX_BLUR_SAMPLES:
        log.info("motion blur of %.1f px: %d samples (capped)", extent_px, MAX_BLUR_SAMPLES)
    return min(samples, MAX_BLUR_SAMPLES)


def _motion_blur(linear: np.ndarray, grid: _Grid, motion: CameraMotion, shutter_s: float,
                 samples: int) -> np.ndarray:
    acc = np.zeros(linear.shape, dtype=np.float32)
    for k in range(samples):
        acc += _remap(linear, _source_maps(grid, motion, shutter_s * ((k + 0.5) / samples - 0.5)))
    return acc * np.float32(1.0 / samples)


def _as_motion(velocity_cam: np.ndarray, angular_velocity_cam: np.ndarray) -> CameraMotion:
    return CameraMotion(tuple(np.ravel(velocity_cam)), tuple(np.ravel(angular_velocity_cam)))


def blur_extent_px(depth: np.ndarray, K: np.ndarray, velocity_cam: np.ndarray,
                   angular_velocity_cam: np.ndarray, shutter_s: float) -> float:
    """The longest motion blur in the image, px: the largest image displacement of a pixel's
    point (depth (H, W) m) between -T/2 and T/2 (T = shutter_s, s); velocities (3,) m/s, rad/s."""
    return _blur_extent(_grid(depth, K, np.shape(depth)),
                        _as_motion(velocity_cam, angular_velocity_cam), shutter_s)


def motion_blur(linear: np.ndarray, depth: np.ndarray, K: np.ndarray, velocity_cam: np.ndarray,
                angular_velocity_cam: np.ndarray, shutter_s: float, samples: int | None = None
                ) -> np.ndarray:
    """Motion blur of linear (H, W[, C]) float32 over an exposure of shutter_s (s), centred on the
    frame time, from depth (H, W) m and the camera's velocity (3,) m/s and angular velocity (3,)
    rad/s (camera frame): the mean of ``samples`` backward warps (default: the longest blur in
    px, rounded up, plus one; at most ``MAX_BLUR_SAMPLES``)."""
    if shutter_s < 0:
        raise ValueError(f"shutter_s must be >= 0 (got {shutter_s!r})")
    linear = np.asarray(linear, dtype=np.float32)
    grid = _grid(depth, K, linear.shape)
    motion = _as_motion(velocity_cam, angular_velocity_cam)
    if samples is None:
        samples = _blur_samples(_blur_extent(grid, motion, shutter_s))
    if samples < 1:
        raise ValueError(f"motion blur samples must be >= 1 (got {samples!r})")
    return _motion_blur(linear, grid, motion, shutter_s, samples)


def _rolling_shutter(linear: np.ndarray, grid: _Grid, motion: CameraMotion, row_time_s: float
                     ) -> np.ndarray:
    rows = linear.shape[0]
    t = (np.arange(rows) - (rows - 1) / 2) * row_time_s
    return _remap(linear, _source_maps(grid, motion, t))


def rolling_shutter(linear: np.ndarray, depth: np.ndarray, K: np.ndarray,
                    velocity_cam: np.ndarray, angular_velocity_cam: np.ndarray,
                    row_time_s: float) -> np.ndarray:
    """Rolling shutter of linear (H, W[, C]) float32: row r is exposed at
    ``(r - (H - 1) / 2) row_time_s`` (s) from the frame time and warped by the camera's motion
    (velocity (3,) m/s, angular velocity (3,) rad/s, camera frame) to it; depth (H, W) m."""
    if row_time_s < 0:
        raise ValueError(f"row_time_s must be >= 0 (got {row_time_s!r})")
    linear = np.asarray(linear, dtype=np.float32)
    return _rolling_shutter(linear, _grid(depth, K, linear.shape),
                            _as_motion(velocity_cam, angular_velocity_cam), row_time_s)


def sensor_noise(linear: np.ndarray, iso: float, rng: np.random.Generator,
                 full_well_e: float = 15000.0, read_noise_e: float = 3.0,
                 base_iso: float = 100.0) -> np.ndarray:
    """Poisson-Gaussian sensor noise on linear values (any shape; negatives count as 0): Poisson
    shot noise of ``linear / g`` electrons plus Gaussian read noise (read_noise_e, electrons), back
    to linear; ``g = (iso / base_iso) / full_well_e``. Variance ``g s + (g read_noise_e)^2``;
    float32, not clipped."""
    for name, value in (("iso", iso), ("full_well_e", full_well_e), ("base_iso", base_iso)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"sensor noise {name} must be > 0 (got {value!r})")
    if not (math.isfinite(read_noise_e) and read_noise_e >= 0):
        raise ValueError(f"sensor noise read_noise_e must be >= 0 (got {read_noise_e!r})")
    g = iso / base_iso / full_well_e
    electrons = rng.poisson(np.maximum(np.asarray(linear, dtype=np.float64), 0.0) / g)
    read = rng.standard_normal(electrons.shape, dtype=np.float32) * np.float32(read_noise_e)
    return (electrons.astype(np.float32) + read) * np.float32(g)


def _check_quality(quality: int) -> None:
    lo, hi = JPEG_QUALITY_RANGE
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) \
            or not lo <= quality <= hi:
        raise ValueError(f"JPEG quality must be an integer in {lo}..{hi} (got {quality!r})")


def jpeg_bytes(rgb: np.ndarray, quality: int) -> bytes:
    """The JPEG file (OpenCV's libjpeg, default 4:2:0 chroma) of an RGB uint8 image (H, W, 3);
    quality 1..100."""
    _check_quality(quality)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"jpeg_bytes wants RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a JPEG")
    return data.tobytes()


def jpeg_decode(data: bytes) -> np.ndarray:
    """A JPEG file's bytes -> RGB uint8 (H, W, 3)."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a decodable JPEG")
    return np.ascontiguousarray(bgr[..., ::-1])


@dataclass(frozen=True)
class CameraEffects:
    """Camera and sensor effects; the defaults leave the image as rendered.

    exposure: "fixed" (gain 2^ev) or "auto" (metered to mid grey, then 2^ev as compensation);
    ev: EV offset (stops); metering: "mean" or "centre" (auto exposure's meter);
    shutter_s: exposure time for motion blur, s (0: none); rolling_row_time_s: readout time per
    row, s (0: global shutter); vignetting: cos^4-law strength in [0, 1] (0: none);
    noise: Poisson-Gaussian sensor noise on/off, at iso (ISO), with full_well_e and read_noise_e
    (electrons) at base_iso."""

    exposure: Literal["fixed", "auto"] = "fixed"
    ev: float = 0.0
    metering: Literal["mean", "centre"] = "mean"
    shutter_s: float = 0.0
    rolling_row_time_s: float = 0.0
    vignetting: float = 0.0
    noise: bool = False
    iso: float = 100.0
    full_well_e: float = 15000.0
    read_noise_e: float = 3.0
    base_iso: float = 100.0

    def __post_init__(self) -> None:
        checks = (
            ("exposure", self.exposure in ("fixed", "auto"), "'fixed' or 'auto'"),
            ("metering", self.metering in ("mean", "centre"), "'mean' or 'centre'"),
            ("ev", math.isfinite(self.ev), "finite"),
            ("shutter_s", math.isfinite(self.shutter_s) and self.shutter_s >= 0, ">= 0"),
            ("rolling_row_time_s",
             math.isfinite(self.rolling_row_time_s) and self.rolling_row_time_s >= 0, ">= 0"),
            ("vignetting", 0.0 <= self.vignetting <= 1.0, "in [0, 1]"),
            ("iso", math.isfinite(self.iso) and self.iso > 0, "> 0"),
            ("full_well_e", math.isfinite(self.full_well_e) and self.full_well_e > 0, "> 0"),
            ("read_noise_e", math.isfinite(self.read_noise_e) and self.read_noise_e >= 0,
             ">= 0"),
            ("base_iso", math.isfinite(self.base_iso) and self.base_iso > 0, "> 0"),
        )
        for name, ok, what in checks:
            if not ok:
                raise ValueError(f"CameraEffects.{name} must be {what} "
                                 f"(got {getattr(self, name)!r})")


def _apply_motion(linear: np.ndarray, depth: np.ndarray, K: np.ndarray, motion: CameraMotion,
                  params: CameraEffects) -> tuple[np.ndarray, float, int]:
    """Motion blur then rolling shutter; returns the image, the longest blur (px), the samples."""
    blur_px, samples = 0.0, 0
    if motion.still or (params.shutter_s == 0 and params.rolling_row_time_s == 0):
        return linear, blur_px, samples
    grid = _grid(depth, K, linear.shape)
    if params.shutter_s > 0:
        blur_px = _blur_extent(grid, motion, params.shutter_s)
        samples = _blur_samples(blur_px)
        linear = _motion_blur(linear, grid, motion, params.shutter_s, samples)
    if params.rolling_row_time_s > 0:
        linear = _rolling_shutter(linear, grid, motion, params.rolling_row_time_s)
    return linear, blur_px, samples


def apply_camera(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, motion: CameraMotion,
                 params: CameraEffects, rng: np.random.Generator | None = None
                 ) -> tuple[np.ndarray, dict[str, float]]:
    """The image the camera writes from a rendered one: rgb sRGB uint8 (H, W, 3), depth (H, W) m
    (inf: sky), K (3, 3), the camera's motion, the effects; rng is needed for noise.

    Returns the sRGB uint8 image (H, W, 3) and info: gain (linear exposure gain), blur_px (the
    longest motion blur, px), blur_samples, clipped_high / clipped_low (share of pixels with a
    channel above 1 / below 0 before the clip)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"apply_camera wants RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if np.shape(depth) != rgb.shape[:2]:
        raise ValueError(f"depth {np.shape(depth)} and image {rgb.shape} differ in size")
    if params.noise and rng is None:
        raise ValueError("CameraEffects.noise needs an rng (numpy Generator)")
    linear = srgb_to_linear(rgb)
    if params.vignetting > 0:
        linear = vignetting(linear, K, params.vignetting)
    gain = exposure_gain(linear, params.exposure, params.ev, params.metering)
    if gain != 1.0:
        linear = linear * np.float32(gain)
    linear, blur_px, samples = _apply_motion(linear, depth, K, motion, params)
    if params.noise:
        linear = sensor_noise(linear, params.iso, rng, params.full_well_e, params.read_noise_e,
                              params.base_iso)
    r, g, b = linear[..., 0], linear[..., 1], linear[..., 2]
    info = {"gain": gain, "blur_px": blur_px, "blur_samples": samples,
            "clipped_high": float(np.mean(np.maximum(np.maximum(r, g), b) > 1.0)),
            "clipped_low": float(np.mean(np.minimum(np.minimum(r, g), b) < 0.0))}
    log.debug("camera effects: %s", info)
    return linear_to_srgb8(linear), info

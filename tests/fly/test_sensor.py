"""Camera and sensor effects (vpsim.fly.sim.sensor): each effect on a synthetic scene built to
show it (dots, edges, lines, flat patches on planes at known depth), checked against its model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vpsim.fly.sim import sensor as S
from vpsim.fly.sim.sensor import CameraEffects, CameraMotion

W, H = 200, 150
F = 150.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])


def plane(depth_m: float) -> np.ndarray:
    """A fronto-parallel plane at depth_m filling the view: depth (H, W) float32."""
    return np.full((H, W), depth_m, dtype=np.float32)


def dot_image(u: int, v: int) -> np.ndarray:
    """A single bright pixel (1.0) on black, linear (H, W) float32."""
    image = np.zeros((H, W), dtype=np.float32)
    image[v, u] = 1.0
    return image


def spread(profile: np.ndarray) -> tuple[float, float]:
    """Centroid and variance (px, px^2) of a 1-D intensity profile."""
    x = np.arange(len(profile))
    centre = float(np.sum(x * profile) / np.sum(profile))
    return centre, float(np.sum((x - centre) ** 2 * profile) / np.sum(profile))


def textured(rng: np.random.Generator) -> np.ndarray:
    """A smooth random colour texture, sRGB uint8 (H, W, 3)."""
    coarse = rng.uniform(0, 255, size=(H // 10, W // 10, 3)).astype(np.float32)
    return np.clip(cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC), 0, 255
                   ).astype(np.uint8)


# --- sRGB ---------------------------------------------------------------------------------------

def test_srgb_round_trip_is_exact_and_matches_the_standard():
    levels = np.arange(256, dtype=np.uint8)
    linear = S.srgb_to_linear(levels)
    assert linear.dtype == np.float32
    assert np.array_equal(S.linear_to_srgb8(linear), levels)
    # IEC 61966-2-1 reference points: 0 -> 0, 255 -> 1, mid grey 0.18 linear ~ sRGB 118
    assert linear[0] == 0.0 and linear[255] == pytest.approx(1.0, abs=1e-7)
    assert S.linear_to_srgb8(np.float32(0.18)) == 118
    s = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.allclose(S.linear_to_srgb(S.srgb_to_linear(s)), s, atol=1e-6)
    # the linear segment below the threshold
    assert S.srgb_to_linear(np.float32(0.04)) == pytest.approx(0.04 / 12.92)
    assert S.linear_to_srgb8(np.array([-0.5, 2.0], dtype=np.float32)).tolist() == [0, 255]


# --- vignetting ---------------------------------------------------------------------------------

def test_vignetting_follows_the_cos4_law():
    flat = np.ones((H, W, 3), dtype=np.float32)
    full = S.vignetting(flat, K, 1.0)
    x0, y0 = (0 - K[0, 2]) / F, (0 - K[1, 2]) / F  # the top-left corner
    cos4 = (1.0 / np.sqrt(1 + x0**2 + y0**2)) ** 4
    assert full[0, 0, 0] == pytest.approx(cos4, rel=1e-5)
    assert full[H // 2, W // 2, 1] == pytest.approx(1.0, abs=1e-4)  # on axis
    half = S.vignetting(flat, K, 0.5)
    assert half[0, 0, 2] == pytest.approx(1 - 0.5 * (1 - cos4), rel=1e-5)
    assert np.array_equal(S.vignetting(flat, K, 0.0), flat)
    with pytest.raises(ValueError, match="vignetting"):
        S.vignetting(flat, K, 1.5)


# --- exposure -----------------------------------------------------------------------------------

def test_exposure_fixed_and_auto():
    rng = np.random.default_rng(1)
    linear = S.srgb_to_linear(textured(rng))
    assert S.exposure_gain(linear, "fixed", 1.0) == 2.0
    assert S.exposure_gain(linear, "fixed", -2.0) == 0.25
    gain = S.exposure_gain(linear, "auto")
    assert S.metered_luminance(linear * gain) == pytest.approx(S.MID_GREY, rel=1e-5)
    # exposure compensation on top of auto
    assert S.exposure_gain(linear, "auto", 1.0) == pytest.approx(2 * gain)
    # a bright centre on a dark surround: centre-weighted metering reads brighter, exposes less
    scene = np.full((H, W, 3), 0.02, dtype=np.float32)
    scene[H // 3:2 * H // 3, W // 3:2 * W // 3] = 0.5
    assert S.metered_luminance(scene, "centre") > 1.3 * S.metered_luminance(scene, "mean")
    centre_gain = S.exposure_gain(scene, "auto", metering="centre")
    assert S.metered_luminance(scene * centre_gain, "centre") == pytest.approx(S.MID_GREY)
    assert centre_gain < S.exposure_gain(scene, "auto", metering="mean")
    # a black frame gets the largest gain, not a division by zero
    assert S.exposure_gain(np.zeros((H, W, 3), np.float32), "auto") == S.AUTO_GAIN_LIMITS[1]
    with pytest.raises(ValueError, match="metering"):
        S.metered_luminance(linear, "spot")


def test_exposure_clips_highlights_and_records_them():
    rng = np.random.default_rng(2)
    rgb = textured(rng)
    out, info = S.apply_camera(rgb, plane(5.0), K, CameraMotion(), CameraEffects(ev=2.0))
    assert info["gain"] == 4.0
    linear = S.srgb_to_linear(rgb)
    expected = np.mean(np.any(linear * 4.0 > 1.0, axis=-1))
    assert 0.05 < info["clipped_high"] == pytest.approx(expected)
    assert np.all(out[np.any(linear * 4.0 > 1.0, axis=-1)].max(axis=-1) == 255)
    assert info["clipped_low"] == 0.0


# --- motion blur --------------------------------------------------------------------------------

@pytest.mark.parametrize("depth_m", [4.0, 8.0])
def test_motion_blur_of_a_sideways_translation_matches_v_t_f_over_z(depth_m):
    v, shutter = 5.0, 0.1
    expected = v * shutter * F / depth_m  # px: 18.75 at 4 m, 9.4 at 8 m
    depth = plane(depth_m)
    image = dot_image(100, 75)
    extent = S.blur_extent_px(depth, K, (v, 0, 0), (0, 0, 0), shutter)
    assert extent == pytest.approx(expected, rel=1e-3)
    blurred = S.motion_blur(image, depth, K, (v, 0, 0), (0, 0, 0), shutter)
    assert blurred.sum() == pytest.approx(1.0, rel=1e-4)  # energy kept
    centre, var = spread(blurred.sum(axis=0))
    length = np.sqrt(12 * var)  # a box blur of length L has variance L^2 / 12
    assert length == pytest.approx(expected, rel=0.1)
    assert centre == pytest.approx(100.0, abs=0.1)  # centred on the frame time
    assert spread(blurred.sum(axis=1))[1] < 0.05  # no vertical blur


def test_motion_blur_of_a_step_edge_10_90_width():
    v, shutter, depth_m = 4.0, 0.1, 3.0
    length = v * shutter * F / depth_m  # 20 px
    edge = np.zeros((H, W, 3), dtype=np.float32)
    edge[:, W // 2:] = 1.0
    blurred = S.motion_blur(edge, plane(depth_m), K, (v, 0, 0), (0, 0, 0), shutter)
    row = blurred[H // 2, :, 0]
    u = np.arange(W)
    at = [np.interp(level, row, u) for level in (0.1, 0.9)]  # row rises monotonically
    assert at[1] - at[0] == pytest.approx(0.8 * length, rel=0.1)  # a ramp of length L


@pytest.mark.parametrize("depth_m", [5.0, np.inf])
def test_motion_blur_of_a_yaw_rotation_is_omega_t_f(depth_m):
    omega, shutter = 1.0, 0.1  # turning about the camera's y axis (yaw when looking ahead)
    depth = plane(depth_m)
    blurred = S.motion_blur(dot_image(100, 75), depth, K, (0, 0, 0), (0, omega, 0), shutter)
    length = np.sqrt(12 * spread(blurred.sum(axis=0))[1])
    assert length == pytest.approx(omega * shutter * F, rel=0.1)


def test_motion_blur_leaves_the_sky_to_the_rotation():
    image = np.random.default_rng(3).uniform(size=(H, W, 3)).astype(np.float32)
    depth = plane(np.inf)
    depth[: H // 2] = 2.0  # near ground in the top half, sky in the bottom half
    blurred = S.motion_blur(image, depth, K, (3.0, 0, 0), (0, 0, 0), 0.05)
    assert np.allclose(blurred[H // 2:], image[H // 2:], atol=1e-5)
    assert not np.allclose(blurred[: H // 2], image[: H // 2], atol=0.05)
    # no motion: the one sample is the image itself
    still = S.motion_blur(image, depth, K, (0, 0, 0), (0, 0, 0), 0.05)
    assert np.allclose(still, image, atol=1e-5)


# --- rolling shutter ----------------------------------------------------------------------------

def line_centres(image: np.ndarray) -> np.ndarray:
    """The sub-pixel column of a single bright vertical line in each row (H,)."""
    u = np.arange(image.shape[1])
    return (image * u).sum(axis=1) / image.sum(axis=1)


@pytest.mark.parametrize(("velocity", "omega"), [((5.0, 0, 0), (0, 0, 0)),
                                                 ((0, 0, 0), (0, 1.25, 0))])
def test_rolling_shutter_skews_vertical_lines(velocity, omega):
    depth_m, row_time = 4.0, 3e-4
    # expected skew over the frame height: v t_row H f / Z (translation), omega t_row H f
    skew = (velocity[0] / depth_m + omega[1]) * row_time * H * F  # 8.4 px
    u = np.arange(W)
    image = np.broadcast_to(np.exp(-0.5 * ((u - 100) / 1.5) ** 2), (H, W)).astype(np.float32)
    warped = S.rolling_shutter(image, plane(depth_m), K, velocity, omega, row_time)
    centres = line_centres(warped)
    slope = np.polyfit(np.arange(H), centres, 1)[0]
    # later rows see the scene after the camera moved right: the line leans left going down
    assert -slope * H == pytest.approx(skew, rel=0.1)
    assert centres[(H - 1) // 2] == pytest.approx(100.0, abs=0.1)  # the centre row at frame time
    global_shutter = S.rolling_shutter(image, plane(depth_m), K, velocity, omega, 0.0)
    assert np.allclose(global_shutter, image, atol=1e-6)


# --- noise --------------------------------------------------------------------------------------

def test_sensor_noise_variance_follows_the_poisson_gaussian_model():
    means = (0.0, 0.05, 0.2, 0.6)
    full_well, read_noise = 15000.0, 3.0
    patches = np.repeat(np.array(means, dtype=np.float32), 50)  # 4 patches 50 px wide
    flat = np.broadcast_to(patches[None, :, None], (H, W, 3)).astype(np.float32)
    stds = []
    for iso in (100, 800, 3200):
        noisy = S.sensor_noise(flat, iso, np.random.default_rng(iso), full_well, read_noise)
        g = iso / 100 / full_well
        for k, mean in enumerate(means):
            values = noisy[:, 50 * k:50 * (k + 1)]
            assert values.mean() == pytest.approx(mean, abs=3 * np.sqrt(g * mean + g * g * 9)
                                                  / np.sqrt(values.size) + 1e-9)
            model = g * mean + (g * read_noise) ** 2
            assert values.var() == pytest.approx(model, rel=0.1)
        stds.append(noisy[:, 100:150].std())
    assert stds[0] < stds[1] < stds[2]  # noise grows with ISO
    again = S.sensor_noise(flat, 800, np.random.default_rng(800), full_well, read_noise)
    assert np.array_equal(again, S.sensor_noise(flat, 800, np.random.default_rng(800),
                                                full_well, read_noise))
    with pytest.raises(ValueError, match="iso"):
        S.sensor_noise(flat, -100, np.random.default_rng(0))


# --- JPEG ---------------------------------------------------------------------------------------

def test_jpeg_size_grows_with_quality_and_round_trips():
    rng = np.random.default_rng(4)
    rgb = textured(rng)
    detail = rng.integers(-6, 7, size=(H, W, 1))  # fine luminance detail for the quantiser
    rgb = np.clip(rgb.astype(np.int16) + detail, 0, 255).astype(np.uint8)
    sizes = [len(S.jpeg_bytes(rgb, q)) for q in (10, 30, 50, 70, 90, 100)]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1] / 3
    decoded = S.jpeg_decode(S.jpeg_bytes(rgb, 100))
    assert decoded.shape == rgb.shape and decoded.dtype == np.uint8
    diff = np.abs(decoded.astype(int) - rgb.astype(int))
    assert diff.mean() < 2.0 and np.percentile(diff, 99) <= 8
    # RGB stays RGB: a red image is red after the round trip, and red to OpenCV (BGR) readers
    red = np.zeros((16, 16, 3), dtype=np.uint8)
    red[..., 0] = 255
    data = S.jpeg_bytes(red, 90)
    assert S.jpeg_decode(data)[8, 8].tolist() == pytest.approx([255, 0, 0], abs=3)
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[8, 8, 2] > 250
    for quality in (0, 101, 50.0):
        with pytest.raises(ValueError, match="quality"):
            S.jpeg_bytes(rgb, quality)


# --- the camera ---------------------------------------------------------------------------------

def test_apply_camera_with_every_effect_off_returns_the_input_bit_for_bit():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth = plane(3.0)
    depth[:20] = np.inf
    moving = CameraMotion((4.0, -1.0, 2.0), (0.3, 0.5, -0.2))
    for motion in (CameraMotion(), moving):  # motion without a shutter time blurs nothing
        out, info = S.apply_camera(rgb, depth, K, motion, CameraEffects())
        assert np.array_equal(out, rgb)
        assert info == {"gain": 1.0, "blur_px": 0.0, "blur_samples": 0,
                        "clipped_high": 0.0, "clipped_low": 0.0}


def test_apply_camera_with_every_effect_on():
    rng = np.random.default_rng(6)
    rgb = textured(rng)
    params = CameraEffects(exposure="auto", metering="centre", shutter_s=0.02,
                           rolling_row_time_s=2e-5, vignetting=0.5, noise=True, iso=400)
    motion = CameraMotion((6.0, 0.0, 1.0), (0.0, 0.4, 0.1))
    out, info = S.apply_camera(rgb, plane(4.0), K, motion, params, np.random.default_rng(7))
    again, _ = S.apply_camera(rgb, plane(4.0), K, motion, params, np.random.default_rng(7))
    assert out.shape == rgb.shape and out.dtype == np.uint8 and np.array_equal(out, again)
    linear = S.vignetting(S.srgb_to_linear(rgb), K, 0.5)
    assert info["gain"] == pytest.approx(S.exposure_gain(linear, "auto", metering="centre"))
    assert info["blur_px"] == pytest.approx(S.blur_extent_px(plane(4.0), K, motion.velocity_cam,
                                                             motion.angular_velocity_cam, 0.02))
    assert info["blur_samples"] == int(np.ceil(info["blur_px"])) + 1
    assert 0.0 <= info["clipped_high"] < 0.5 and 0.0 <= info["clipped_low"] < 0.5
    with pytest.raises(ValueError, match="rng"):
        S.apply_camera(rgb, plane(4.0), K, motion, params)
    with pytest.raises(ValueError, match="depth"):
        S.apply_camera(rgb, plane(4.0)[:-1], K, motion, params, np.random.default_rng(7))
    with pytest.raises(ValueError, match="depth"):
        S.motion_blur(S.srgb_to_linear(rgb), plane(4.0).T, K, (1, 0, 0), (0, 0, 0), 0.01)


@pytest.mark.parametrize(("setting", "value"), [
    ("shutter_s", -0.01), ("rolling_row_time_s", -1e-5), ("iso", -100.0), ("iso", 0.0),
    ("vignetting", 1.5), ("exposure", "manual"), ("metering", "spot"), ("ev", float("nan")),
    ("read_noise_e", -1.0), ("full_well_e", 0.0)])
def test_camera_effects_validation_names_the_setting(setting, value):
    with pytest.raises(ValueError, match=f"CameraEffects.{setting} "):
        CameraEffects(**{setting: value})


def test_camera_motion_validation():
    assert CameraMotion(np.array([1.0, 2.0, 3.0])).velocity_cam == (1.0, 2.0, 3.0)
    assert CameraMotion().still and not CameraMotion(angular_velocity_cam=(0, 0, 0.1)).still
    with pytest.raises(ValueError, match="velocity_cam"):
        CameraMotion((1.0, 2.0))
    with pytest.raises(ValueError, match="angular_velocity_cam"):
        CameraMotion(angular_velocity_cam=(0.0, np.nan, 0.0))

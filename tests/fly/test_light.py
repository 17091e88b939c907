"""The light of the renderer (issue 15): the sun's direction (angles, or a place and a time by
pvlib), the default light that reproduces the images of before bit for bit, the sky-lit scene of
a sun below the horizon, and cast shadows (a box on the ground: the shadow falls where the sun
vector puts it, the same from every view, at the ambient level; none on the sun side).

Real TinyRenderer renders of a 1 x 1 x 2 m box scene (built once); deterministic.
"""

from __future__ import annotations

import datetime as dt
import logging
import time

import cv2
import numpy as np
import pybullet
import pytest
import trimesh

from vpsim.core.camera import Intrinsics, poses
from vpsim.core.settings import SceneSettings
from vpsim.fly.sim import render as R
from vpsim.fly.sim.render import Light, Renderer
from vpsim.fly.sim.sun import Sun, sun_at, sun_direction, sun_from_angles
from vpsim.scene.stage import build_scene, load_scene

BOX = (1.0, 1.0, 2.0)  # x, y, z (m), standing on the ground at the origin
SUN = (120.0, 40.0)  # azimuth (deg clockwise from north), elevation (deg)
# the NREL SPA report's example (Reda & Andreas, NREL/TP-560-34302, Table A4.1): Golden,
# Colorado, 2003-10-17 12:30:30 local time (UTC-7): topocentric zenith 50.11162 deg (refraction
# included), azimuth 194.34024 deg
SPA_PLACE = (39.742476, -105.1786, 1830.14)
SPA_TIME = dt.datetime(2003, 10, 17, 19, 30, 30, tzinfo=dt.timezone.utc)
SPA_ELEVATION, SPA_AZIMUTH = 90.0 - 50.11162, 194.34024


def _pose(position, target) -> tuple[np.ndarray, np.ndarray]:
    position = np.asarray(position, dtype=np.float64)
    d = np.asarray(target, dtype=np.float64) - position
    rot, t = poses(position[None], (d / np.linalg.norm(d))[None])
    return rot[0], t[0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("box")
    box = trimesh.creation.box(BOX)
    box.apply_translation([0.0, 0.0, BOX[2] / 2])
    (out / "box.obj").write_text(box.export(file_type="obj"))
    settings = SceneSettings(patches=60, texture_size=256, keep_position=True)
    return load_scene(build_scene(out / "box.obj", out / "scene", settings))


@pytest.fixture
def lit(renderer):
    """The module's renderer; its light is back to the default afterwards."""
    yield renderer
    renderer.light = Light()


def _renders(renderer: Renderer, lights: list[Light], k: Intrinsics, rot, t) -> list[R.Frame]:
    frames = []
    for light in lights:
        renderer.light = light
        frames.append(renderer.render(k, rot, t))
    return frames


def _ground_points(k: Intrinsics, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points where each pixel's viewing ray meets z = 0."""
    centre = -rot.T @ t
    v, u = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1) @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        return centre + rays * (-centre[2] / rays[..., 2])[..., None]


def _shadow_polygon(sun: np.ndarray) -> np.ndarray:
    """The box's shadow on the ground, cast along the sun: the convex hull (M, 2),
    counter-clockwise, of its footprint and of its top's projection along -sun onto z = 0."""
    hx, hy = BOX[0] / 2, BOX[1] / 2
    foot = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    top = foot - BOX[2] / sun[2] * sun[:2]
    hull = cv2.convexHull(np.concatenate([foot, top]).astype(np.float32)).reshape(-1, 2)
    hull = hull.astype(np.float64)
    area = np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1])
    return hull if area > 0 else hull[::-1]


def _signed_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance (N,) of points (N, 2) outside a convex counter-clockwise polygon (negative
    inside: minus the distance to its boundary; outside, a lower bound of the distance)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    outward = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    return np.einsum("nmk,mk->nm", points[:, None, :] - polygon[None], outward).max(axis=1)


# --------------------------------------------------------------------------------------------
# the sun


def test_sun_direction_azimuth_is_clockwise_from_north_in_enu():
    for azimuth, expected in [(0, [0, 1, 0]), (90, [1, 0, 0]), (180, [0, -1, 0]),
                              (270, [-1, 0, 0])]:
        np.testing.assert_allclose(sun_direction(azimuth, 0.0), expected, atol=1e-12)
    np.testing.assert_allclose(sun_direction(37.0, 90.0), [0, 0, 1], atol=1e-12)
    d = sun_direction(*SUN)
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert np.degrees(np.arcsin(d[2])) == pytest.approx(SUN[1])
    assert np.degrees(np.arctan2(d[0], d[1])) % 360 == pytest.approx(SUN[0])
    sun = sun_from_angles(450.0, 30.0)  # azimuths wrap
    assert sun.azimuth_deg == pytest.approx(90.0) and not sun.below_horizon
    np.testing.assert_allclose(sun.direction, sun_direction(90.0, 30.0))
    with pytest.raises(ValueError):
        Sun(0.0, 95.0)


def test_sun_at_matches_the_spa_reference_position():
    sun = sun_at(*SPA_PLACE[:2], SPA_TIME, altitude_m=SPA_PLACE[2])
    assert sun.elevation_deg == pytest.approx(SPA_ELEVATION, abs=0.5)
    assert sun.azimuth_deg == pytest.approx(SPA_AZIMUTH, abs=0.5)
    print(f"\nSPA example: elevation {sun.elevation_deg:.4f} deg (reference {SPA_ELEVATION:.4f}), "
          f"azimuth {sun.azimuth_deg:.4f} deg (reference {SPA_AZIMUTH:.4f})")
    # the same instant as local time (UTC-7), and as a naive UTC time
    local = SPA_TIME.astimezone(dt.timezone(dt.timedelta(hours=-7)))
    assert sun_at(*SPA_PLACE[:2], local, SPA_PLACE[2]) == sun
    assert sun_at(*SPA_PLACE[:2], SPA_TIME.replace(tzinfo=None), SPA_PLACE[2]) == sun
    np.testing.assert_allclose(sun.direction, sun_direction(sun.azimuth_deg, sun.elevation_deg))
    # an hour later the sun is lower and further west
    later = sun_at(*SPA_PLACE[:2], SPA_TIME + dt.timedelta(hours=1), SPA_PLACE[2])
    assert later.elevation_deg < sun.elevation_deg and later.azimuth_deg > sun.azimuth_deg


def test_sun_below_the_horizon_warns_and_lights_by_the_sky(caplog):
    with caplog.at_level(logging.WARNING, logger="vpsim.fly.sim.sun"):
        night = sun_at(*SPA_PLACE[:2], SPA_TIME - dt.timedelta(hours=12), SPA_PLACE[2])
    assert night.below_horizon and night.elevation_deg < -10
    assert "below the horizon" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="vpsim.fly.sim.sun"):
        assert sun_from_angles(250.0, -3.0).below_horizon
        assert not sun_from_angles(250.0, 3.0).below_horizon
    assert caplog.text.count("below the horizon") == 1
    sky = Light.from_sun(night)
    assert sky.diffuse == 0 and sky.specular == 0 and not sky.shadows and not sky.direct
    day = Light.from_sun(sun_from_angles(*SUN))
    assert day.direct and day.shadows and day.ambient == R.LIGHT_AMBIENT
    np.testing.assert_allclose(day.direction, sun_direction(*SUN))


def test_a_light_from_below_renders_the_sky_lit_scene(lit, caplog):
    """Direct light from below the horizon is ignored: every pixel of the target and the
    ground is floor(ambient x texel), the texel read from an ambient = 1 render."""
    k = Intrinsics(320, 240, 250.0, 250.0, 159.5, 119.5)
    rot, t = _pose([4.0, -3.0, 3.0], [0.0, 0.0, 0.8])
    with caplog.at_level(logging.WARNING, logger="vpsim.fly.sim.render"):
        below = Light((0.3, 0.5, -0.2), shadows=True)
        lit.light = below
    assert "below the horizon" in caplog.text and not below.direct
    frame, albedo = _renders(lit, [below, Light(ambient=1.0, diffuse=0.0)], k, rot, t)
    drawn = np.isfinite(frame.depth_m)
    assert drawn.mean() > 0.5
    expected = np.floor(R.LIGHT_AMBIENT * albedo.rgb[drawn].astype(np.float64))
    assert np.abs(frame.rgb[drawn] - expected).max() <= 1


# --------------------------------------------------------------------------------------------
# the default light


def test_default_light_reproduces_the_old_images_bit_for_bit(client, lit):
    """Renderer(light=None) and the explicit Light of the old constants give the frame the old
    getCameraImage call (fixed sun (0.35, -0.45, 0.82), ambient 0.6, diffuse 0.4, no specular,
    no shadow map) gives."""
    assert Light() == Light((0.35, -0.45, 0.82), 0.6, 0.4, 0.0, False)
    k = Intrinsics(333, 201, 300.0, 330.0, 180.25, 90.6)
    rot, t = _pose([3.0, -2.0, 2.5], [0.0, 0.0, 0.9])
    default = lit.render(k, rot, t)
    old_direction = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
    _, _, rgba, depth, seg = pybullet.getCameraImage(
        k.width, k.height, viewMatrix=R.view_matrix(rot, t),
        projectionMatrix=R.projection_matrix(k, lit.near, lit.far),
        lightDirection=[float(x) for x in old_direction], lightColor=[1.0, 1.0, 1.0],
        lightAmbientCoeff=0.6, lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0, shadow=0,
        renderer=pybullet.ER_TINY_RENDERER, physicsClientId=client)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(k.height, k.width, 4)[:, :, :3]
    seg = np.asarray(seg).reshape(k.height, k.width)
    drawn = seg >= 0
    assert drawn.mean() > 0.5
    np.testing.assert_array_equal(default.rgb[drawn], rgb[drawn])
    np.testing.assert_array_equal(default.mask, seg == lit.target_uid)
    metric = R.depth_to_metric(np.asarray(depth).reshape(k.height, k.width), lit.near, lit.far)
    np.testing.assert_array_equal(default.depth_m[drawn], metric[drawn])
    for distortion in (None, (-0.12, 0.03)):
        lit.light = Light()
        a = lit.render(k, rot, t, distortion=distortion)
        lit.light = Light((0.35, -0.45, 0.82), 0.6, 0.4)
        b = lit.render(k, rot, t, distortion=distortion)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
    with pytest.raises(ValueError):
        Light((0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        Light(ambient=-0.1)


# --------------------------------------------------------------------------------------------
# shadows


def test_box_shadow_falls_where_the_sun_vector_says(lit):
    """Looking straight down at the box: the pixels the shadows change are the ground inside
    the box's shadow polygon (cast along the sun), at the ambient level; none on the sun side,
    none on the box."""
    sun = sun_from_angles(*SUN)
    k = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    position = np.array([0.3, -0.2, 10.0])
    rot, t = _pose(position, position - [0.0, 0.0, 1.0])
    plain, shadowed, ambient = _renders(
        lit, [Light.from_sun(sun, shadows=False), Light.from_sun(sun), Light(sun.direction,
                                                                             diffuse=0.0)],
        k, rot, t)
    changed = (plain.rgb != shadowed.rgb).any(axis=2)
    ground = np.isfinite(plain.depth_m) & ~plain.mask
    # the expected shadow: the polygon projected into the image, where the ground is seen
    polygon = _shadow_polygon(sun.direction)
    corners = np.concatenate([polygon, np.zeros((len(polygon), 1))], axis=1)
    cam = corners @ rot.T + t
    uv = k.fx * cam[:, :2] / cam[:, 2:] + [k.cx, k.cy]
    region = np.zeros((k.height, k.width), dtype=np.uint8)
    cv2.fillPoly(region, [np.round(uv * 256).astype(np.int32)], 1, shift=8)
    expected = region.astype(bool) & ground
    assert expected.sum() > 3000
    assert not (changed & plain.mask).any(), "a convex box does not shadow itself"
    iou = (changed & expected).sum() / (changed | expected).sum()
    ys, xs = np.nonzero(changed)
    ye, xe = np.nonzero(expected)
    offset = np.hypot(xs.mean() - xe.mean(), ys.mean() - ye.mean())
    extent = np.abs(np.array([xs.min() - xe.min(), xs.max() - xe.max(), ys.min() - ye.min(),
                              ys.max() - ye.max()]))
    print(f"\nbox shadow: {changed.sum()} px (expected {expected.sum()}), IoU {iou:.4f}, "
          f"centroid {offset:.2f} px off, extent within {extent.max()} px")
    assert iou >= 0.97
    assert offset <= 1.0
    assert extent.max() <= 2
    # no shadow on the sun side of the box
    points = _ground_points(k, rot, t)[..., :2]
    toward_sun = points @ (sun.direction[:2] / np.linalg.norm(sun.direction[:2]))
    sun_side = ground & (toward_sun > 0.75)
    assert sun_side.sum() > 10000 and not (changed & sun_side).any()
    # the shadowed pixels are at the ambient level: an ambient-only render's within one level
    diff = np.abs(shadowed.rgb[changed].astype(int) - ambient.rgb[changed].astype(int))
    assert diff.max() <= 1
    # and the unshadowed ones are the plain render's, bit for bit
    np.testing.assert_array_equal(shadowed.rgb[~changed], plain.rgb[~changed])


@pytest.mark.parametrize("view", ["north-west", "west-distorted"])
def test_box_shadow_is_the_same_from_every_view(lit, view):
    """From oblique views with other cameras (and with lens distortion), the shadowed ground
    points are inside the shadow polygon and the ground points inside it are shadowed (to the
    ground footprint of a pixel); the box's faces lit by the sun keep their light."""
    sun = sun_from_angles(*SUN)
    if view == "north-west":
        k, distortion = Intrinsics(800, 600, 700.0, 680.0, 390.2, 310.7), None
        rot, t = _pose([-4.0, 4.5, 4.0], [-0.6, 0.3, 0.5])
    else:
        k, distortion = Intrinsics(641, 479, 560.0, 580.0, 330.2, 228.7), (-0.15, 0.04)
        rot, t = _pose([-5.0, -1.5, 3.0], [-0.6, 0.3, 0.5])
    frames = []
    for light in (Light.from_sun(sun, shadows=False), Light.from_sun(sun)):
        lit.light = light
        frames.append(lit.render(k, rot, t, distortion=distortion))
    plain, shadowed = frames
    changed = (plain.rgb != shadowed.rgb).any(axis=2)
    ground = np.isfinite(plain.depth_m) & ~plain.mask
    if distortion is None:
        points = _ground_points(k, rot, t)
    else:  # each output pixel shows the ideal pixel it is sampled at
        rays = R.pixel_rays(k, distortion).astype(np.float64) @ rot
        centre = -rot.T @ t
        points = centre + rays * (-centre[2] / rays[..., 2])[..., None]
    # a pixel's footprint on the ground: its depth / focal, over the viewing ray's incidence
    depth = np.where(ground, plain.depth_m, 1.0)
    incidence = abs(rot[2, 2])  # the optical axis' vertical component
    footprint = 2.0 * depth / min(k.fx, k.fy) / max(incidence, 0.3)
    polygon = _shadow_polygon(sun.direction)
    sd = np.full(ground.shape, np.inf)
    sd[ground] = _signed_distance(points[ground][:, :2], polygon)
    inside = ground & (sd < -footprint)
    outside = ground & (sd > footprint)
    assert inside.sum() > 2000
    recall = (changed & inside).sum() / inside.sum()
    stray = (changed & outside).sum()
    print(f"\n{view}: {changed.sum()} shadowed px, {recall:.4f} of the polygon's inside, "
          f"{stray} outside it")
    assert recall >= 0.995 and stray <= 0.002 * changed.sum()
    # the box: its faces towards the sun are lit, those away from it get no direct light
    # (distorted: inside its edge, where the bilinear resampling blends in the shadowed ground)
    box = plain.mask
    if distortion is not None:
        box = cv2.erode(box.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert box.sum() > 2000 and not (changed & box).any()


def test_target_shadows_itself(client, tmp_path):
    """An L-shaped target (a wall beside a low block): the wall's shadow falls on the block's
    top, where the block's own ray cast says; no acne on the lit faces."""
    wall = trimesh.creation.box((0.3, 2.0, 2.0))
    wall.apply_translation([0.9, 0.0, 1.0])  # east of the block, 5 cm from it
    block = trimesh.creation.box((1.4, 2.0, 0.5))
    block.apply_translation([0.0, 0.0, 0.25])
    mesh = trimesh.util.concatenate([wall, block])
    (tmp_path / "l.obj").write_text(mesh.export(file_type="obj"))
    settings = SceneSettings(patches=60, texture_size=256, keep_position=True)
    scene = load_scene(build_scene(tmp_path / "l.obj", tmp_path / "scene", settings))
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        r = Renderer(cid, scene, seed=0, ground_size_m=30.0)
        sun = sun_from_angles(90.0, 60.0)  # from the east: the wall shades the block's top
        k = Intrinsics(400, 300, 320.0, 320.0, 199.5, 149.5)
        position = np.array([0.0, 0.0, 7.0])
        rot, t = _pose(position, position - [0.0, 0.0, 1.0])
        plain, shadowed = _renders(r, [Light.from_sun(sun, shadows=False),
                                       Light.from_sun(sun)], k, rot, t)
        r.close()
    finally:
        pybullet.disconnect(cid)
    changed = (plain.rgb != shadowed.rgb).any(axis=2)
    points = _ground_points(k, rot, t)  # z = 0 points: lift those on the block's top
    top = plain.mask & (np.abs(plain.depth_m - 6.5) < 0.01)
    on_top = -rot.T @ t + (points - (-rot.T @ t)) * (6.5 / 7.0)
    # the wall (west face x = 0.75, 2 m high) shades the top (z = 0.5, x up to 0.7) from
    # x = 0.75 - 1.5 / tan 60 deg = -0.12 to its east edge
    x = on_top[..., 0]
    edge = 0.75 - (2.0 - 0.5) / np.tan(np.radians(60.0))
    m = 0.05  # a pixel on the top is 2 cm: the shadow's edge within a few
    shade, sunny = top & (x > edge + m) & (x < 0.7 - m), top & (x < edge - m)
    assert shade.sum() > 1000 and sunny.sum() > 1000
    assert changed[shade].all()
    assert not changed[sunny].any()
    # the wall's sunlit face (x = 1.0, facing east) and top are not shadowed
    wall_top = plain.mask & (np.abs(plain.depth_m - 5.0) < 0.01)
    assert wall_top.sum() > 500 and not changed[wall_top].any()


def test_frame_time_with_and_without_shadows_1000x667(lit):
    sun = sun_from_angles(*SUN)
    k = Intrinsics(1000, 667, 833.0, 833.0, 499.5, 333.0)
    rot, t = _pose([-5.0, 4.0, 3.0], [-0.6, 0.3, 0.8])
    times = {}
    for name, light in (("plain", Light.from_sun(sun, shadows=False)),
                        ("shadows", Light.from_sun(sun))):
        lit.light = light
        lit.render(k, rot, t)
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            lit.render(k, rot, t)
            best = min(best, time.perf_counter() - t0)
        times[name] = best
    print(f"\nframe time 1000x667 box: {times['plain'] * 1e3:.0f} ms without shadows, "
          f"{times['shadows'] * 1e3:.0f} ms with (best of 3)")
    assert times["shadows"] < 3.0

"""Procedural surface materials and the contrast measure (vpsim.scene.materials)."""

from __future__ import annotations

import hashlib
import json
import math

import cv2
import numpy as np
import pytest
import trimesh

from vpsim.scene import materials, texture
from vpsim.scene.materials import Material

#: patch side (texels) of the keypoint tests: 0.26 MP, a quarter second per material
PATCH = 512
#: sha256 of the `noise` texture of NOISE_POINTS before materials existed (vpsim 66e31a6)
NOISE_SHA256 = "2878d346809a051af3e406eebd250cf1908371f35acdff5ca5d4ab1bb901d2f0"
#: sha256 of the 256^2 atlas of the 1 x 1 x 2 m box (0.3 m edges, seed 3) at 66e31a6
ATLAS_SHA256 = "db1d9fd82f92c8e50dbd9abff9a8dd7137443ee8ccb3aa570703ad9ca3d7d0e3"


@pytest.fixture(scope="module")
def stats() -> dict[str, dict[str, float]]:
    """contrast stats per material at its defaults, on a PATCH^2 patch, seed 0."""
    return {name: materials.material_contrast(Material(name), 0, PATCH)
            for name in materials.MATERIALS}


def test_noise_is_the_original_texture_bit_for_bit() -> None:
    points = np.random.default_rng(1).uniform(-1.5, 1.5, (4000, 3))
    digest = hashlib.sha256()
    for diagonal, seed in [(2.0, 7), (0.37, 0), (55.0, 123)]:
        colours = materials.material_texture(points * diagonal, diagonal, seed, Material("noise"))
        assert np.array_equal(colours, texture.solid_texture(points * diagonal, diagonal, seed))
        digest.update(colours.tobytes())
    assert digest.hexdigest() == NOISE_SHA256
    box = trimesh.creation.box([1.0, 1.0, 2.0])
    render = texture.procedural_render_mesh(box.vertices, box.faces, 0.3, 256,
                                            float(np.linalg.norm([1, 1, 2])), seed=3)
    assert hashlib.sha256(render.image.tobytes()).hexdigest() == ATLAS_SHA256


@pytest.mark.parametrize("name", materials.MATERIALS)
def test_materials_are_deterministic_per_seed_and_pointwise(name: str) -> None:
    points = np.random.default_rng(2).random((3000, 3))
    material = Material(name)
    a = materials.material_texture(points, 2.0, 7, material)
    assert a.shape == (3000, 3) and a.dtype == np.uint8
    assert np.array_equal(a, materials.material_texture(points, 2.0, 7, material))
    other = materials.material_texture(points, 2.0, 8, material)
    assert not np.array_equal(a, other)
    # a point's colour does not depend on the other points
    assert np.array_equal(materials.material_texture(points[:10], 2.0, 7, material), a[:10])


def test_materials_are_ordered_by_contrast_and_keypoints(stats) -> None:
    order = ["noise", "stone", "concrete", "painted"]
    rms = [stats[name]["rms_contrast"] for name in order]
    sift = [stats[name]["sift_per_mp"] for name in order]
    assert rms == sorted(rms, reverse=True) and len(set(rms)) == 4, rms
    assert sift == sorted(sift, reverse=True) and len(set(sift)) == 4, sift
    assert rms[0] > 0.7 and rms[-1] < 0.05  # high contrast ... near uniform
    assert sift[0] > 3 * sift[1] and sift[1] > 3 * sift[2] and sift[2] > sift[3] > 0


def test_stone_is_a_low_saturation_grey_beige() -> None:
    rgb = materials.material_patch(Material("stone"), 0, 128).reshape(-1, 3).astype(float)
    mean = rgb.mean(axis=0)
    assert mean[0] > mean[1] > mean[2]  # warm: beige
    assert (mean.max() - mean.min()) / mean.mean() < 0.25  # and greyish
    assert np.abs(rgb - rgb.mean(axis=1, keepdims=True)).mean() < 10  # little chroma


@pytest.mark.parametrize("name", materials.MATERIALS)
def test_contrast_scales_the_rms_contrast(name: str) -> None:
    rms = [
        materials.contrast_stats(materials.material_patch(Material(name, contrast=c), 0, 256))[
            "rms_contrast"
        ]
        for c in (0.25, 0.5, 1.0, 2.0)
    ]
    assert rms == sorted(rms) and len(set(rms)) == 4, rms
    # half the deviation, half the RMS contrast; noise clips and its mean luminance drops with it
    low, high = (0.4, 0.75) if name == "noise" else (0.45, 0.58)
    assert low < rms[1] / rms[2] < high, rms


def test_zero_contrast_is_the_uniform_mean_colour() -> None:
    image = materials.material_patch(Material("stone", contrast=0.0), 0, 64)
    assert np.all(image == image[0, 0])
    assert np.array_equal(image[0, 0], np.round(np.array(materials.RECIPES["stone"].mean) * 255))
    assert materials.contrast_stats(image)["rms_contrast"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("name", materials.MATERIALS)
def test_coarser_features_give_fewer_keypoints(stats, name: str) -> None:
    coarse = materials.material_contrast(Material(name, feature_scale=2.0), 0, PATCH)
    assert coarse["sift_per_mp"] < stats[name]["sift_per_mp"]


def test_feature_scale_magnifies_the_texture() -> None:
    """The texture at feature_scale 2 is the texture at 1 seen at half the coordinates."""
    points = np.random.default_rng(3).random((3000, 3))
    fine = materials.material_texture(points, 2.0, 5, Material("concrete"))
    coarse = materials.material_texture(2 * points, 2.0, 5, Material("concrete", feature_scale=2))
    diff = np.abs(fine.astype(int) - coarse.astype(int))
    assert diff.max() <= 1 and np.mean(diff == 0) > 0.99


def test_the_atlas_bakes_the_material() -> None:
    box = trimesh.creation.box([1.0, 1.0, 2.0])
    diagonal = float(np.linalg.norm([1, 1, 2]))
    stone = Material("stone", feature_scale=8.0)  # smooth at the texel: centroids compare
    render = texture.procedural_render_mesh(box.vertices, box.faces, 0.3, 256, diagonal, 3, stone)
    uv = render.uv[render.faces].mean(axis=1)
    tx = np.floor(uv[:, 0] * 256).astype(int)
    ty = np.floor((1 - uv[:, 1]) * 256).astype(int)
    world = render.vertices[render.faces].mean(axis=1)
    expected = materials.material_texture(world, diagonal, 3, stone).astype(int)
    assert np.median(np.abs(render.image[ty, tx].astype(int) - expected)) <= 2
    assert render.image.astype(float).mean(axis=2).std() < 40  # not the noise texture's contrast


def test_contrast_stats_of_known_images() -> None:
    flat = np.full((200, 300, 3), 128, dtype=np.uint8)
    stats = materials.contrast_stats(flat)
    assert stats["rms_contrast"] == pytest.approx(0.0, abs=1e-12)
    assert stats["sift_keypoints"] == 0.0
    assert stats["megapixels"] == pytest.approx(0.06)
    assert stats["mean_luminance"] == pytest.approx(((128 / 255 + 0.055) / 1.055) ** 2.4)
    # black and white halves: linear Y 0 and 1, std / mean = 1
    halves = np.zeros((64, 64, 3), dtype=np.uint8)
    halves[:, 32:] = 255
    assert materials.contrast_stats(halves)["rms_contrast"] == pytest.approx(1.0)
    # pure green carries 0.7152 of the luminance of white
    green = np.zeros((16, 16, 3), dtype=np.uint8)
    green[..., 1] = 255
    assert materials.contrast_stats(green)["mean_luminance"] == pytest.approx(0.7152)


@pytest.mark.parametrize(
    "kwargs",
    [{"name": "marble"}, {"name": "noise", "contrast": -0.1}, {"contrast": math.nan},
     {"contrast": math.inf}, {"feature_scale": 0.0}, {"feature_scale": -2.0},
     {"feature_scale": math.nan}],
)
def test_bad_materials_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="noise, stone, concrete, painted|contrast|feature_scale"):
        Material(**kwargs)


def test_unknown_material_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="'marble'; known: noise, stone, concrete, painted"):
        Material("marble")


@pytest.mark.parametrize(
    "image",
    [np.zeros((8, 8), np.uint8), np.zeros((8, 8, 4), np.uint8), np.zeros((8, 8, 3), float)],
)
def test_contrast_stats_takes_rgb_uint8_only(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="uint8"):
        materials.contrast_stats(image)


def test_patch_needs_a_size() -> None:
    with pytest.raises(ValueError, match="16 texels"):
        materials.material_patch(Material(), 0, 8)


def test_the_settings_name_the_materials_and_a_scene_bakes_the_one_asked(tmp_path):
    """SceneSettings.texture_material takes exactly the known materials; a scene built with
    one bakes it (lower contrast than the rich noise) and records it in scene.json."""
    from vpsim.core.errors import InputError
    from vpsim.core.settings import MATERIAL_NAMES, SceneSettings
    from vpsim.scene.materials import MATERIALS, contrast_stats
    from vpsim.scene.stage import build_scene

    assert MATERIAL_NAMES == MATERIALS
    with pytest.raises(InputError, match="texture_material must be one of"):
        SceneSettings(texture_material="marble").validate()
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    (tmp_path / "box.obj").write_text(box.export(file_type="obj"))
    stats = {}
    for name in ("noise", "painted"):
        scene_json = build_scene(tmp_path / "box.obj", tmp_path / name,
                                 SceneSettings(patches=50, texture_size=256,
                                               texture_material=name), "box")
        record = json.loads(scene_json.read_text())
        assert json.dumps(record).count(f'"name": "{name}"') >= 1
        image = cv2.imread(str(scene_json.parent / record["render"]["texture"]))[:, :, ::-1]
        stats[name] = contrast_stats(np.ascontiguousarray(image))["rms_contrast"]
    assert stats["painted"] < 0.2 * stats["noise"]

"""GSD as an input (`--gsd`, `[plan] gsd_mm`): the stand-off it sets, the achieved GSD per
patch plan.json reports, and the bad input."""

import json

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from vpsim.cli import main
from vpsim.core.camera import Intrinsics
from vpsim.core.errors import InputError
from vpsim.core.settings import PlanSettings, load_scene_file
from vpsim.plan.gsd import achieved_gsd, stand_off_settings
from vpsim.plan.stage import load_visibility
from vpsim.scene.stage import load_scene

FAST = ["--patches", "300", "--candidates", "150", "--iterations", "2", "--gamma", "1"]
CAMERA = Intrinsics(3000, 2000, 2500.0, 2500.0, 1499.5, 999.5)  # 30 mm equivalent


@pytest.fixture(scope="module")
def gsd_plan(tmp_path_factory):
    mesh = tmp_path_factory.mktemp("mesh") / "box.obj"
    mesh.write_text(trimesh.creation.box((1.0, 0.8, 1.2)).export(file_type="obj"))
    out = tmp_path_factory.mktemp("gsd") / "run"
    assert main(["-q", "plan", str(mesh), "-o", str(out), "--gsd", "0.8", *FAST]) == 0
    return out


def test_the_stand_off_is_gsd_times_focal_capped_by_fod_max():
    settings = PlanSettings(fod_min_m=0.5, fod_max_m=5.0, gsd_mm=0.8)
    assert stand_off_settings(settings, CAMERA).fod_max_m == pytest.approx(2.0)
    coarse = PlanSettings(fod_min_m=0.5, fod_max_m=5.0, gsd_mm=10.0)
    assert stand_off_settings(coarse, CAMERA).fod_max_m == 5.0
    assert stand_off_settings(PlanSettings(), CAMERA) == PlanSettings()
    slim = Intrinsics(3000, 2000, 2500.0, 2000.0, 1499.5, 999.5)  # the coarser axis decides
    assert stand_off_settings(settings, slim).fod_max_m == pytest.approx(1.6)


def test_a_gsd_inside_fod_min_is_refused():
    with pytest.raises(InputError, match="FOD min"):
        stand_off_settings(PlanSettings(fod_min_m=0.5, gsd_mm=0.1), CAMERA)
    with pytest.raises(InputError, match="GSD"):
        PlanSettings(gsd_mm=-1.0).validate()


def test_achieved_gsd_is_the_finest_seeing_view():
    centroids = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    positions = np.array([[0.0, 0.0, 2.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    visibility = sp.csr_matrix(np.array([[1, 0], [1, 0], [1, 0]], dtype=bool))
    fronto, along = achieved_gsd(visibility, np.array([0, 1]), positions, centroids, normals,
                                 1000.0)
    # view 1 is nearer (sqrt 2 m) but slanted by 45 deg: finer fronto, coarser along the slope
    assert fronto[0] == pytest.approx(np.sqrt(2.0))
    assert along[0] == pytest.approx(2.0)  # view 0 head-on at 2 m beats sqrt 2 / cos 45 = 2
    assert np.isnan(fronto[1]) and np.isnan(along[1])


def test_a_gsd_plan_keeps_every_view_within_the_stand_off(gsd_plan):
    plan = json.loads((gsd_plan / "plan.json").read_text())
    assert plan["constraints"]["gsd_mm"] == 0.8
    assert plan["constraints"]["fod_max_m"] == pytest.approx(2.0)
    assert plan["settings"]["fod_max_m"] == 5.0  # the settings as given
    scene = load_scene(gsd_plan / "scene")
    visibility = load_visibility(gsd_plan / "visibility.npz")
    positions = np.array([vp["position"] for vp in plan["viewpoints"]])
    seen = visibility[[vp["candidate"] for vp in plan["viewpoints"]]].toarray()
    assert seen.any()
    for k in range(len(positions)):
        distance = np.linalg.norm(scene.patch_centroids[seen[k]] - positions[k], axis=1)
        assert np.all(distance <= 2.0 + 1e-9)
    gsd = plan["gsd"]
    achieved = np.array([np.nan if v is None else v for v in gsd["patch_gsd_mm"]])
    seen_any = seen.any(axis=0)
    np.testing.assert_array_equal(np.isfinite(achieved), seen_any)
    assert np.all(achieved[seen_any] <= 0.8 + 1e-3)
    assert gsd["achieved_mm"]["p90"] <= 0.8 and gsd["achieved_mm"]["median"] > 0
    assert gsd["share_meeting_asked"] == pytest.approx(seen_any.mean())


def test_the_cli_refuses_a_gsd_the_camera_cannot_give(tmp_path, capsys):
    mesh = tmp_path / "box.obj"
    mesh.write_text(trimesh.creation.box((1.0, 0.8, 1.2)).export(file_type="obj"))
    assert main(["-q", "plan", str(mesh), "-o", str(tmp_path / "p"), "--gsd", "0.1",
                 *FAST]) == 2
    assert "FOD min" in capsys.readouterr().err


def test_the_scene_file_key(tmp_path):
    (tmp_path / "box.obj").write_text(trimesh.creation.box((1, 1, 1)).export(file_type="obj"))
    path = tmp_path / "box.toml"
    path.write_text('[scene]\nmesh = "box.obj"\n[plan]\ngsd_mm = 1.5\n')
    assert load_scene_file(path).plan.gsd_mm == 1.5
    path.write_text('[scene]\nmesh = "box.obj"\n[plan]\ngsd_mm = 0\n')
    with pytest.raises(InputError, match="GSD"):
        load_scene_file(path)


def test_the_plan_summary_states_the_achieved_gsd(gsd_plan, capsys):
    from vpsim.cli import _summarise_plan

    _summarise_plan(gsd_plan / "plan.json")
    out = capsys.readouterr().out
    assert "achieved GSD per patch: median" in out and "reach the 0.8 mm/px asked" in out

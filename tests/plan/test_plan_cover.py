"""`vpsim plan` with the exact cover, the triangulation angle and the view graph: what plan.json
records, that the rule holds in the written plan, and the new options' bad input."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from vpsim.cli import main
from vpsim.core.camera import Intrinsics
from vpsim.core.settings import CameraSettings, PlanSettings, load_scene_file
from vpsim.plan.cover import CoverProblem, CoverResult, patch_counts
from vpsim.plan.pairs import PairRule
from vpsim.plan.stage import Planner, PlanResult, _reported_cover, load_visibility
from vpsim.plan.visibility import PatchArrays
from vpsim.scene.stage import load_scene

FAST = ["--patches", "300", "--candidates", "150", "--iterations", "2"]


@pytest.fixture(scope="module")
def box_obj(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.obj"
    path.write_text(trimesh.creation.box((1.0, 0.8, 1.2)).export(file_type="obj"))
    return path


@pytest.fixture(scope="module")
def ilp_plan(tmp_path_factory, box_obj):
    out = tmp_path_factory.mktemp("ilp") / "run"
    code = main(["-q", "plan", str(box_obj), "-o", str(out), "--solver", "ilp",
                 "--triangulation-angle", "5,40", "--ilp-time-limit", "30", *FAST])
    assert code == 0
    return out


def angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    cos = u @ v / np.linalg.norm(u) / np.linalg.norm(v)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_ilp_plan_records_the_cover_block(ilp_plan):
    plan = json.loads((ilp_plan / "plan.json").read_text())
    cover = plan["details"]["cover"]
    assert cover["solver"] == "ilp" and cover["status"] in ("optimal", "time limit")
    assert cover["requirement"] == "triangulation"
    assert cover["triangulation_angle_deg"] == [5.0, 40.0]
    assert cover["count"] <= cover["improve"]["after"] <= cover["greedy_count"]
    assert cover["improve"]["before"] == cover["greedy_count"]
    assert cover["lp_bound"] is not None and cover["lp_bound"] <= cover["count"] + 1e-6
    assert cover["mip_gap"] is not None and cover["mip_gap"] >= 0
    assert cover["scope"] in ("all candidates", f"a pool of {cover['ilp']['model']['pool']} "
                                                "candidates")
    assert cover["ilp"]["lp_bound"] <= cover["count"] + 1e-6  # the solved model's own LP
    assert cover["count_final"] == plan["n_viewpoints"] >= cover["count"]
    # the documented fields are still there and mean what they meant
    assert plan["schema"] == "vpsim.plan/1" and plan["gamma"] == 2
    counts = np.array(plan["patch_counts"])
    assert plan["coverage"] == pytest.approx(np.mean(counts >= plan["gamma"]))
    assert plan["requirement"]["kind"] == "triangulation"
    assert np.all(np.array(plan["patch_views"]) >= counts)
    assert plan["settings"]["solver"] == "ilp"
    assert plan["settings"]["triangulation_angle_deg"] == [5.0, 40.0]


def test_every_claimed_patch_has_a_valid_pair_in_the_written_plan(ilp_plan):
    plan = json.loads((ilp_plan / "plan.json").read_text())
    scene = load_scene(ilp_plan / "scene")
    visibility = load_visibility(ilp_plan / "visibility.npz")
    rows = [vp["candidate"] for vp in plan["viewpoints"]]
    positions = np.array([vp["position"] for vp in plan["viewpoints"]])
    seen = visibility[rows].toarray()
    counts = np.array(plan["patch_counts"])
    for p in np.flatnonzero(counts >= 2):
        rays = positions[seen[:, p]] - scene.patch_centroids[p]
        assert any(5 <= angle_deg(rays[i], rays[j]) <= 40
                   for i in range(len(rays)) for j in range(i + 1, len(rays))), p
    np.testing.assert_array_equal(plan["patch_views"], seen.sum(axis=0))


def test_view_graph_is_recorded_and_connected(ilp_plan):
    plan = json.loads((ilp_plan / "plan.json").read_text())
    graph = plan["view_graph"]
    assert graph["k"] == 10 and graph["angle_deg"] == [5.0, 40.0] and graph["repaired"]
    assert {"edges", "n_components", "added_views", "components"} <= set(graph)
    assert len(graph["components"]) == plan["n_viewpoints"]
    n = plan["n_viewpoints"]
    for i, j, shared in graph["edges"]:
        assert 0 <= i < j < n and shared >= graph["k"]
    if graph["connected"]:
        assert graph["n_components"] == 1
    else:
        assert any("view graph" in w for w in plan["warnings"])


def test_plain_paper_cover_when_everything_is_switched_off(tmp_path, box_obj, capsys):
    out = tmp_path / "plain"
    assert main(["-q", "plan", str(box_obj), "-o", str(out), "--triangulation-angle", "off",
                 "--view-graph-k", "off", "--no-improve", *FAST]) == 0
    plan = json.loads((out / "plan.json").read_text())
    cover = plan["details"]["cover"]
    assert cover["solver"] == "greedy" and cover["improve"] is None and cover["ilp"] is None
    assert cover["count"] == cover["greedy_count"] == plan["n_viewpoints"]
    assert plan["requirement"]["kind"] == "views" and plan["view_graph"] is None
    assert plan["patch_counts"] == plan["patch_views"]
    assert plan["coverable_definition"] == "patches seen by >= gamma of this plan's candidates"
    assert plan["settings"]["triangulation_angle_deg"] is None


@pytest.mark.parametrize("argv, needle", [
    (["--triangulation-angle", "40,5"], "triangulation angle"),
    (["--triangulation-angle=-1,30"], "triangulation angle"),
    (["--triangulation-angle", "banana"], "triangulation-angle"),
    (["--view-graph-k", "0"], "view graph"),
    (["--view-graph-k", "many"], "view-graph-k"),
    (["--solver", "cplex"], "solver"),
    (["--ilp-time-limit", "0"], "ilp_time_limit_s"),
])
def test_bad_cover_options_exit_2_with_one_line(tmp_path, capsys, box_obj, argv, needle):
    code = main(["plan", str(box_obj), "-o", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle.lower() in err[0].lower(), err


def test_scene_file_and_json_round_trip_of_the_new_settings(tmp_path, box_obj):
    path = tmp_path / "s.toml"
    path.write_text(f'[scene]\nmesh = "{box_obj.as_posix()}"\n[plan]\nsolver = "ilp"\n'
                    "triangulation_angle_deg = [10, 30]\nview_graph_min_shared = false\n")
    plan = load_scene_file(path).plan
    assert plan.solver == "ilp" and plan.triangulation_angle_deg == (10, 30)
    assert plan.view_graph_min_shared is None
    again = PlanSettings(**json.loads(json.dumps(dataclasses.asdict(plan))))
    assert again == plan


def test_a_cover_made_elsewhere_is_scored_with_the_rule(ilp_plan):
    """An imported mission hands write_plan plain counts: they are rescored, so that its
    patch_counts equal the planner's for the same viewpoints."""
    plan = json.loads((ilp_plan / "plan.json").read_text())
    scene = load_scene(ilp_plan / "scene")
    visibility = load_visibility(ilp_plan / "visibility.npz")
    rows = np.array([vp["candidate"] for vp in plan["viewpoints"]])
    with np.load(ilp_plan / "candidates.npz") as cands:
        from vpsim.plan.stage import Candidates

        candidates = Candidates(cands["positions"], cands["directions"], cands["iteration"])
    counts = patch_counts(visibility, rows)
    plain = CoverResult(rows, counts, patch_counts(visibility) >= 2, 2)
    settings = PlanSettings(**{k: v for k, v in plan["settings"].items()})
    result = PlanResult(candidates, visibility, plain, {}, [], [], {})
    cover, graph = _reported_cover(scene, settings, result)
    np.testing.assert_array_equal(cover.counts, plan["patch_counts"])
    assert cover.requirement == "triangulation" and graph["repaired"] is False
    assert graph["edges"] == plan["view_graph"]["edges"]
    rule = PairRule.from_geometry(visibility, candidates.positions, scene.patch_centroids,
                                  (5.0, 40.0))
    np.testing.assert_array_equal(CoverProblem(visibility, 2, rule).counts(rows), cover.counts)


def test_the_planners_solid_of_a_mesh_split_at_its_seams_is_closed():
    # every face with vertices of its own, as a textured mesh's UV seams leave it: the solid
    # that bounds the sampling space must still read as closed (else every position is
    # tested exactly against the mesh)
    box = trimesh.creation.box((1.0, 0.8, 1.2))
    box.apply_translation([0.0, 0.0, 0.6])
    soup = trimesh.Trimesh(box.triangles.reshape(-1, 3), np.arange(36).reshape(-1, 3),
                           process=False)
    assert not soup.is_watertight
    planner = Planner(soup, PatchArrays.from_corners(box.triangles),
                      Intrinsics.from_settings(CameraSettings()), PlanSettings())
    assert planner.solid.is_watertight and len(planner.solid.faces) == 12
    assert planner.space.ambiguous is None

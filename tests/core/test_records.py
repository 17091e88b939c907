"""The stage records (vpsim.core.records): one reader and one writer each, schemas and field
types checked on read, unknown fields kept, the skip-if-current check."""

import json
from pathlib import Path

import numpy as np
import pytest

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.records import (
    Capture,
    CapturesRecord,
    MetricsRecord,
    PlanRecord,
    PlanScene,
    ReconSummary,
    SceneRecord,
    Viewpoint,
)


def a_plan() -> PlanRecord:
    return PlanRecord(method="sampling", gamma=2, seed=0, input_hash="abc",
                      scene=PlanScene(name="box", mesh="../scene/target.ply"),
                      camera={"width": 64, "height": 48, "fx": 50.0, "fy": 50.0,
                              "cx": 31.5, "cy": 23.5},
                      patch_counts=np.array([2, 3, 0]),
                      viewpoints=[Viewpoint(id=0, position=np.array([1.0, 2.0, 3.0]),
                                            direction=[0.0, 0.0, -1.0])])


def test_a_record_written_reads_back_equal_with_its_schema_first(tmp_path: Path) -> None:
    path = a_plan().write(tmp_path / "plan.json")
    data = json.loads(path.read_text())
    assert list(data)[:4] == ["schema", "method", "gamma", "seed"]
    assert data["schema"] == "vpsim.plan/1" and list(data)[-1] == "outputs"
    assert data["patch_counts"] == [2, 3, 0] and data["viewpoints"][0]["position"] == [1, 2, 3]
    again = PlanRecord.read(tmp_path)  # the folder is enough
    assert again.path == path and again.viewpoints[0].position == [1.0, 2.0, 3.0]
    assert again.scene.name == "box" and again.scene.patches is None
    assert again.to_json() == data


def test_unknown_fields_are_kept_and_written_back(tmp_path: Path) -> None:
    path = tmp_path / "captures.json"
    path.write_text(json.dumps({"schema": "vpsim.captures/1", "future_field": {"a": 1},
                                "captures": [{"viewpoint_id": 3, "image": "images/a.png",
                                              "note": "hand-made"}]}))
    record = CapturesRecord.read(path)
    assert record.extra == {"future_field": {"a": 1}}
    assert record.captures[0].extra == {"note": "hand-made"}
    record.write(tmp_path / "again.json")
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["future_field"] == {"a": 1} and again["captures"][0]["note"] == "hand-made"


def test_fields_only_some_writers_fill_are_left_out_when_unset(tmp_path: Path) -> None:
    flown = CapturesRecord(captures=[Capture(viewpoint_id=0, image="images/vp_0000.png")])
    assert "sitl" not in flown.to_json() and "mission" not in flown.to_json()
    flown.sitl = {"listen": "udpin:127.0.0.1:14550"}
    assert flown.to_json()["sitl"]["listen"].startswith("udpin")
    assert flown.output_files() == ["images/vp_0000.png"]


@pytest.mark.parametrize("text, message", [
    ('{"schema": "vpsim.plan/1", "gamma": "two"}', "plan.gamma should be an integer"),
    ('{"schema": "vpsim.plan/1", "gamma": true}', "plan.gamma should be an integer"),
    ('{"schema": "vpsim.plan/1", "viewpoints": [{"id": 1}]}', "lacks the field "
     "plan.viewpoints[0].position"),
    ('{"schema": "vpsim.plan/1", "viewpoints": {"id": 1}}', "plan.viewpoints should be a list"),
    ('{"schema": "vpsim.plan/1", "scene": []}', "plan.scene should be a JSON object"),
    ('{"schema": "vpsim.plan/1", "patch_counts": [1, 2.5]}', "plan.patch_counts[1] should"),
    ('{"schema": "vpsim.captures/1"}', "got a flight's captures.json"),
    ('[1, 2]', "not an object"),
    ('{"schema": "vpsim.plan/1"', "not JSON"),
])
def test_a_bad_record_names_the_file_and_the_field(tmp_path: Path, text: str,
                                                   message: str) -> None:
    path = tmp_path / "plan.json"
    path.write_text(text)
    with pytest.raises(InputError) as caught:
        PlanRecord.read(path)
    assert message in str(caught.value) and str(path) in str(caught.value)


def test_a_number_field_takes_an_integer_and_require_names_what_is_missing(
        tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"schema": "vpsim.recon/1", "mean_track_length": 3,
                                "registered": 4}))
    summary = ReconSummary.read(path)
    assert summary.mean_track_length == 3 and summary.registered_names == []
    with pytest.raises(InputError, match="lacks the field.*flight, mode"):
        summary.require("flight", "mode", "registered")
    with pytest.raises(InputError, match="no reconstruction here"):
        ReconSummary.read(tmp_path / "elsewhere", missing="no reconstruction here")


def test_current_needs_the_same_inputs_and_intact_outputs(tmp_path: Path) -> None:
    artifacts.write_bytes(tmp_path / "report.html", b"<html>")
    record = MetricsRecord(input_hash="h1", claimed_coverage=0.5,
                           outputs=artifacts.output_digests(tmp_path, [tmp_path / "report.html"]))
    path = record.write(tmp_path / "metrics.json")
    assert MetricsRecord.current(path, "h1", "evaluation").claimed_coverage == 0.5
    assert MetricsRecord.current(path, "h2", "evaluation") is None
    assert PlanRecord.current(path, "h1", "plan") is None  # another schema
    (tmp_path / "report.html").write_bytes(b"<html> changed")
    assert MetricsRecord.current(path, "h1", "evaluation") is None
    with pytest.raises(InputError, match="report.html"):
        MetricsRecord.read(path).check_outputs()
    path.write_text(json.dumps({"schema": "vpsim.metrics/1", "input_hash": "h1",
                                "gamma": "x"}))
    assert MetricsRecord.current(path, "h1", "evaluation") is None  # mangled: made again


def test_a_scene_record_needs_its_meshes(tmp_path: Path) -> None:
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"schema": "vpsim.scene/1", "target": {"mesh": "target.ply"}}))
    with pytest.raises(InputError, match="lacks the field scene.patches"):
        SceneRecord.read(tmp_path)
    path.write_text(json.dumps({"schema": "vpsim.scene/1", "target": {"mesh": "target.ply"},
                                "patches": {"mesh": "patches.ply"}, "scale": 0.001,
                                "bounds": [[0, 0, 0], [1, 2, 3]]}))
    scene = SceneRecord.read(tmp_path)
    assert scene.patches["mesh"] == "patches.ply" and scene.bounds[1] == [1, 2, 3]


def test_a_plan_without_viewpoints_is_refused(tmp_path: Path) -> None:
    (tmp_path / "plan.json").write_text('{"schema": "vpsim.plan/1", "camera": {}}')
    with pytest.raises(InputError, match="lacks the field plan.viewpoints"):
        PlanRecord.read(tmp_path)

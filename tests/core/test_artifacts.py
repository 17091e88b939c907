"""Content hashes of inputs and settings (vpsim.core.artifacts.settings_hash)."""

from __future__ import annotations

import os
from pathlib import Path

from vpsim.core.artifacts import settings_hash


def test_a_missing_file_hashes_by_content_not_by_its_name(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    old = os.getcwd()
    try:
        os.chdir(tmp_path / "a")
        here = settings_hash(Path("points.ply"), {"tau": 1})
        os.chdir(tmp_path / "b")
        there = settings_hash(Path("points.ply"), {"tau": 1})
    finally:
        os.chdir(old)
    assert here == there  # missing is missing, wherever the command runs
    (tmp_path / "empty.ply").write_bytes(b"")
    assert settings_hash(tmp_path / "empty.ply", {"tau": 1}) != here
    assert settings_hash("points.ply", {"tau": 1}) != here  # a value is not a missing file


def test_files_hash_by_their_bytes_and_json_by_its_content(tmp_path: Path) -> None:
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    a.write_bytes(b"ply 1")
    b.write_bytes(b"ply 1")
    assert settings_hash(a, 1) == settings_hash(b, 1)
    b.write_bytes(b"ply 2")
    assert settings_hash(a, 1) != settings_hash(b, 1)
    assert settings_hash(a, 1) != settings_hash(a, 2)
    c, d = tmp_path / "c.json", tmp_path / "d.json"
    c.write_text('{"a": 1, "b": [2]}')
    d.write_text('{\n  "b": [2],\n  "a": 1\n}')  # the same record, laid out otherwise
    assert settings_hash(c) == settings_hash(d)


def test_a_record_hashes_by_what_it_says_not_how_long_it_took(tmp_path: Path) -> None:
    """A plan made again, identical but for its timings, changes no downstream hash (so
    `--force plan` does not re-fly an identical plan); a changed viewpoint does."""
    import json

    plan = {"schema": "vpsim.plan/1", "viewpoints": [{"id": 0, "position": [1, 2, 3]}],
            "timings_s": {"total": 2.1}, "details": {"cover": {"times_s": {"greedy": 0.4}}}}
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    first = settings_hash(path, {"wind": 2})
    plan["timings_s"]["total"] = 9.9
    plan["details"]["cover"]["times_s"]["greedy"] = 3.0
    path.write_text(json.dumps(plan, indent=2))
    assert settings_hash(path, {"wind": 2}) == first
    plan["viewpoints"][0]["position"] = [1, 2, 4]
    path.write_text(json.dumps(plan))
    assert settings_hash(path, {"wind": 2}) != first


def test_a_flight_flown_again_hashes_the_same(tmp_path: Path, box_plan: Path) -> None:
    """captures.json of two flights of one plan differ only in how long they took (wall-clock
    figures of the simulation and the renderer): the reconstruction's input hash is equal."""
    from vpsim.core.settings import FlySettings
    from vpsim.fly.stage import run_flight

    settings = FlySettings(image_scale=0.1, wind_mps=0.0, gust_mps=0.0)
    first = run_flight(box_plan, tmp_path / "a", settings)
    second = run_flight(box_plan, tmp_path / "b", settings)
    assert first.read_bytes() != second.read_bytes()  # the timings differ ...
    assert settings_hash(first) == settings_hash(second)  # ... and nothing else

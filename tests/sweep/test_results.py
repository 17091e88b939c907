"""A sweep's aggregation (vpsim.sweep.results, vpsim.sweep.report) on hand-made results: the
rows of sweep.csv, the per-patch counts and probabilities of patches.csv, the Pareto front
and the best settings per method."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from vpsim.sweep.report import best_settings, pareto_front
from vpsim.sweep.results import (
    flatten,
    patch_tables,
    run_rows,
    write_patches_csv,
    write_sweep_csv,
)
from vpsim.sweep.spec import Run

PATCH_COLUMNS = ["patch_id", "centroid_x", "centroid_y", "centroid_z", "claimed", "realised"]


def make_run(root: Path, key: str, status: str, claimed: list[int] | None,
             realised: list[int] | None, values: dict, method: str = "sampling",
             scene: str = "S", metrics: dict | None = None, views: int = 10) -> Run:
    folder = root / "runs" / key
    (folder / "eval").mkdir(parents=True)
    (folder / "plan").mkdir()
    (folder / "plan" / "plan.json").write_text(json.dumps(
        {"viewpoints": [{}] * views, "n_candidates": 100, "coverage": 0.9}))
    if claimed is not None:
        with open(folder / "eval" / "patches.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(PATCH_COLUMNS)
            for i, (c, r) in enumerate(zip(claimed, realised, strict=True)):
                writer.writerow([i, i, 2 * i, 0.5, c, r])
    if metrics is not None:
        (folder / "eval" / "metrics.json").write_text(json.dumps(metrics))
    (folder / "result.json").write_text(json.dumps({"status": status}))
    return Run({"plan": {"method": method}}, values, key, scene, "P" + key)


def test_patch_counts_and_probabilities_over_the_runs(tmp_path):
    runs = [make_run(tmp_path, "a", "ok", [1, 1, 0, 1], [1, 0, 0, 1], {}),
            make_run(tmp_path, "b", "ok", [1, 1, 1, 0], [1, 1, 0, 0], {}),
            make_run(tmp_path, "c", "failed", [1, 1, 0, 0], [0, 0, 0, 0], {}),  # counts: 0
            make_run(tmp_path, "d", "error", [1, 1, 1, 1], [1, 1, 1, 1], {}),  # refused: not
            make_run(tmp_path, "e", "ok", [1, 1], [1, 1], {}),  # other patches: left out
            make_run(tmp_path, "f", "ok", None, None, {}),  # no evaluation
            make_run(tmp_path, "g", "ok", [0, 1], [0, 1], {}, scene="T")]  # another target
    results = {r.key: json.loads((tmp_path / "runs" / r.key / "result.json").read_text())
               for r in runs}
    tables = {t.scene_key: t for t in patch_tables(tmp_path, runs, results)}
    s = tables["S"]
    assert s.runs == 3
    np.testing.assert_array_equal(s.claimed, [3, 3, 1, 1])
    np.testing.assert_array_equal(s.realised, [2, 1, 0, 1])
    np.testing.assert_array_equal(s.claimed_and_realised, [2, 1, 0, 1])
    np.testing.assert_allclose(s.probability, [2 / 3, 1 / 3, 0, 1 / 3])
    np.testing.assert_allclose(s.centroids[2], [2, 4, 0.5])
    assert tables["T"].runs == 1
    write_patches_csv(tmp_path / "patches.csv", list(tables.values()))
    with open(tmp_path / "patches.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 4 + 2
    first = rows[0]
    assert first["scene"] == "S" and first["runs"] == "3" and first["claimed"] == "3"
    assert float(first["realisation_probability"]) == pytest.approx(2 / 3, abs=1e-4)
    assert float(first["realised_when_claimed"]) == pytest.approx(2 / 3, abs=1e-4)
    assert rows[2]["realised_when_claimed"] == "0"
    assert rows[4]["realised_when_claimed"] == ""  # never claimed: no conditional share


def test_rows_carry_the_axes_every_scalar_metric_and_the_cost(tmp_path):
    metrics = {"schema": "vpsim.metrics/1", "plan": "../plan/plan.json",
               "realised_coverage": 0.9, "accuracy_m": {"median": 0.002, "p90": 0.01},
               "pose_error": {"position_m": {"median": 0.01}}, "images": [{"a": 1}],
               "failure": None, "claimed_not_realised_ids": [1, 2]}
    runs = [make_run(tmp_path, "a", "ok", [1], [1], {"fly.wind_mps": 2.0, "seed": 0},
                     metrics=metrics, views=12),
            make_run(tmp_path, "b", "ok", [1], [1], {"fly.wind_mps": 4.0, "seed": 0})]
    results = {"a": {"status": "ok", "wall_s": 12.5, "attempts": 2, "worker": "1"}}
    rows = run_rows(tmp_path, ["fly.wind_mps", "seed"], runs, results)
    a, b = rows
    assert a["run"] == "a" and a["status"] == "ok" and a["fly.wind_mps"] == 2.0
    assert a["n_views"] == 12 and a["plan_coverage"] == 0.9 and a["plan.method"] == "sampling"
    assert a["accuracy_m.median"] == 0.002 and a["pose_error.position_m.median"] == 0.01
    assert a["wall_s"] == 12.5 and a["attempts"] == 2 and a["worker"] == "1"
    for gone in ("schema", "plan", "images", "claimed_not_realised_ids"):
        assert gone not in a
    assert "failure" in a and a["failure"] is None
    assert b["status"] == "not run" and "realised_coverage" not in b
    write_sweep_csv(tmp_path / "sweep.csv", rows)
    with open(tmp_path / "sweep.csv", newline="") as handle:
        read = list(csv.DictReader(handle))
    assert read[1]["realised_coverage"] == "" and read[0]["realised_coverage"] == "0.9"
    assert list(read[0])[:5] == ["run", "status", "reason", "fly.wind_mps", "seed"]
    assert flatten({"a": {"b": {"c": 1}}, "d": [1]}) == {"a.b.c": 1}


def test_the_pareto_front_keeps_only_the_unbeaten_runs():
    views = np.array([10, 12, 8, 12, 15, 10])
    realised = np.array([0.90, 0.95, 0.85, 0.93, 0.95, 0.88])
    front = pareto_front(views, realised)
    assert front.tolist() == [2, 0, 1]  # (8, .85), (10, .90), (12, .95)
    # no run off the front beats a run on it on both counts
    for i in set(range(len(views))) - set(front.tolist()):
        assert any(views[j] <= views[i] and realised[j] >= realised[i] for j in front)
    assert pareto_front(np.array([5]), np.array([0.5])).tolist() == [0]


def test_best_settings_pool_the_seeds_of_each_grid_point_per_method():
    def row(method, gamma, seed, realised, views):
        return {"plan.method": method, "plan.gamma": gamma, "seed": seed, "n_views": views,
                "realised_coverage": realised, "claimed_coverage": 0.96, "completeness": 0.9,
                "status": "ok"}
    rows = [row("sampling", 2, 0, 0.90, 30), row("sampling", 2, 1, 0.94, 32),  # mean .92
            row("sampling", 3, 0, 0.92, 40), row("sampling", 3, 1, 0.92, 42),  # .92, more views
            row("offset", 2, 0, 0.80, 60), row("offset", 3, 0, 0.85, 70),
            {**row("offset", 4, 0, None, 90), "status": "failed"}]
    best = {b["method"]: b for b in best_settings(rows, ["plan.gamma"])}
    assert best["sampling"]["values"] == {"plan.gamma": 2}  # the tie goes to fewer views
    assert best["sampling"]["runs"] == 2
    assert best["sampling"]["realised_coverage"] == pytest.approx(0.92)
    assert best["sampling"]["n_views"] == pytest.approx(31)
    assert best["offset"]["values"] == {"plan.gamma": 3}
    planned = best_settings([{**r, "plan_coverage": r["n_views"] / 100} for r in rows],
                            ["plan.gamma"], metric="plan_coverage")
    assert {b["method"]: b["values"]["plan.gamma"] for b in planned} == {"sampling": 3,
                                                                         "offset": 4}

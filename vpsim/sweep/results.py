"""A sweep's tables: ``sweep.csv`` (a row per run: its axis values, its outcome, every metric
of its metrics.json, its cost) and ``patches.csv`` (a row per patch of each target: how often
the runs claimed it, realised it, and the probability of both)."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpsim.core import artifacts
from vpsim.sweep.spec import Run

#: metrics.json keys that say where things are or what the file is, not how the run went
NOT_METRICS = {"schema", "input_hash", "plan", "recon", "flight", "outputs",
               "claimed_not_realised_ids", "tau_definition", "distance_method",
               "observing_images_definition"}
COST_COLUMNS = ("wall_s", "cpu_s", "peak_mb", "engine_s", "attempts", "worker")


@dataclass
class PatchTable:
    """Per target (scene key): patch ids (P,), centroids (P, 3) m, and over its R runs the
    times each patch was claimed and realised (P,) and R."""

    scene_key: str
    patch_ids: np.ndarray
    centroids: np.ndarray
    claimed: np.ndarray
    realised: np.ndarray
    claimed_and_realised: np.ndarray
    runs: int

    @property
    def probability(self) -> np.ndarray:
        """(P,) the share of runs that realised each patch."""
        return self.realised / max(self.runs, 1)


def flatten(record: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The scalar values of a JSON record, nested keys joined by dots (lists left out)."""
    flat: dict[str, Any] = {}
    for key, value in record.items():
        if not prefix and key in NOT_METRICS:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, name + "."))
        elif value is None or isinstance(value, bool | int | float | str):
            flat[name] = value
    return flat


def run_rows(out_dir: Path, columns: list[str], runs: list[Run],
             results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """A row per run (in the runs' order): key, status, reason, the axis values, the plan's
    view count and coverage, every metric and the run's cost."""
    rows = []
    for run in runs:
        result = results.get(run.key, {"status": "not run"})
        folder = Path(out_dir) / "runs" / run.key
        row: dict[str, Any] = {"run": run.key, "status": result["status"],
                               "reason": result.get("reason")}
        row.update({column: run.values.get(column) for column in columns})
        row["plan.method"] = run.config["plan"]["method"]
        row.update(_plan_summary(folder / "plan" / "plan.json"))
        metrics = _read_json(folder / "eval" / "metrics.json")
        if metrics is not None and result["status"] != "not run":
            row.update(flatten(metrics))
        row.update({column: result.get(column) for column in COST_COLUMNS})
        rows.append(row)
    return rows


def write_sweep_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """``rows`` as CSV, the union of their columns in first-seen order."""
    names: dict[str, None] = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(names), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return artifacts.write_bytes(path, buffer.getvalue().encode("utf-8"))


def patch_tables(out_dir: Path, runs: list[Run],
                 results: dict[str, dict[str, Any]]) -> list[PatchTable]:
    """Per target, the patches' claim and realisation over the runs that finished with an
    evaluation (a failed reconstruction counts: it realised nothing)."""
    tables: dict[str, PatchTable] = {}
    for run in runs:
        if results.get(run.key, {}).get("status") not in ("ok", "failed"):
            continue
        patches = _read_patches(Path(out_dir) / "runs" / run.key / "eval" / "patches.csv")
        if patches is None:
            continue
        ids, centroids, claimed, realised = patches
        table = tables.get(run.scene_key)
        if table is None or len(table.patch_ids) != len(ids):
            if table is not None:
                continue  # not the same patches: a scene key names one target's patches
            table = tables[run.scene_key] = PatchTable(
                run.scene_key, ids, centroids, np.zeros(len(ids), int),
                np.zeros(len(ids), int), np.zeros(len(ids), int), 0)
        table.claimed += claimed
        table.realised += realised
        table.claimed_and_realised += claimed & realised
        table.runs += 1
    return list(tables.values())


def write_patches_csv(path: Path, tables: list[PatchTable]) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["scene", "patch_id", "centroid_x", "centroid_y", "centroid_z", "runs",
                     "claimed", "realised", "claimed_and_realised", "realisation_probability",
                     "realised_when_claimed"])
    for t in tables:
        for k in range(len(t.patch_ids)):
            when = t.claimed_and_realised[k] / t.claimed[k] if t.claimed[k] else ""
            writer.writerow([t.scene_key, int(t.patch_ids[k]),
                             *(f"{c:.6g}" for c in t.centroids[k]), t.runs,
                             int(t.claimed[k]), int(t.realised[k]),
                             int(t.claimed_and_realised[k]), f"{t.probability[k]:.4g}",
                             f"{when:.4g}" if when != "" else ""])
    return artifacts.write_bytes(path, buffer.getvalue().encode("utf-8"))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def _plan_summary(plan_path: Path) -> dict[str, Any]:
    """The plan's view count, candidates and coverage (what a planner-only sweep compares)."""
    plan = _read_json(plan_path) or {}
    views = plan.get("viewpoints")
    return {"n_views": len(views) if isinstance(views, list) else None,
            "n_candidates": plan.get("n_candidates"), "plan_coverage": plan.get("coverage")}


def _read_patches(path: Path) -> tuple[np.ndarray, ...] | None:
    """(ids, centroids (P, 3), claimed (P,) bool, realised (P,) bool) of an evaluation's
    patches.csv; None when it has none."""
    try:
        with open(path, encoding="utf-8", newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError:
        return None
    if not rows:
        return None
    ids = np.array([int(r["patch_id"]) for r in rows])
    centroids = np.array([[float(r[f"centroid_{a}"]) for a in "xyz"] for r in rows])
    claimed = np.array([r["claimed"] == "1" for r in rows])
    realised = np.array([r["realised"] == "1" for r in rows])
    return ids, centroids, claimed, realised

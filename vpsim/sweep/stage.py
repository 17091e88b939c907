"""``vpsim sweep``: a sweep's entry (:func:`run_sweep_stage`): the runs of a spec run on Dask
(:mod:`vpsim.sweep.engine`) into DIR/runs/<key>/, then DIR/sweep.json (the runs and what each
did), DIR/sweep.csv, DIR/patches.csv and DIR/sweep.html, written also when the sweep is
interrupted (from the runs finished so far)."""

from __future__ import annotations

import logging
from pathlib import Path

from vpsim.core import artifacts
from vpsim.sweep.engine import SweepOptions, SweepResult, read_result, run_sweep
from vpsim.sweep.report import patch_corners, write_sweep_report
from vpsim.sweep.results import patch_tables, run_rows, write_patches_csv, write_sweep_csv
from vpsim.sweep.spec import Run, Spec

log = logging.getLogger(__name__)

SWEEP_SCHEMA = "vpsim.sweep/1"


def run_sweep_stage(spec: Spec, runs: list[Run], out_dir: Path,
                    options: SweepOptions) -> SweepResult:
    """Run what the sweep still needs, then write its tables and page (also after Ctrl-C)."""
    out_dir = Path(out_dir).resolve()
    result: SweepResult | None = None
    try:
        result = run_sweep(spec, runs, out_dir, options)
        return result
    finally:
        write_outputs(spec, runs, out_dir, result)


def write_outputs(spec: Spec, runs: list[Run], out_dir: Path,
                  result: SweepResult | None) -> None:
    """sweep.json, sweep.csv, patches.csv and sweep.html from the runs' result.json files."""
    results = {run.key: r for run in runs if (r := read_result(out_dir, run.key)) is not None}
    artifacts.write_json(out_dir / "sweep.json", {
        "schema": SWEEP_SCHEMA, "spec": str(spec.path.resolve()), "columns": spec.columns,
        "runs": [{"key": run.key, "values": run.values, "scene_key": run.scene_key,
                  "plan_key": run.plan_key, "status": results.get(run.key, {}).get(
                      "status", "not run")} for run in runs]})
    rows = run_rows(out_dir, spec.columns, runs, results)
    write_sweep_csv(out_dir / "sweep.csv", rows)
    tables = patch_tables(out_dir, runs, results)
    write_patches_csv(out_dir / "patches.csv", tables)
    corners = []
    for table in tables:
        run = next(r for r in runs if r.scene_key == table.scene_key)
        corners.append((table, _corners_of(out_dir, run)))
    statuses = [r["status"] for r in results.values()]
    summary = {"runs": len(runs),
               "counts": {s: statuses.count(s) for s in ("ok", "failed", "error")},
               "cpu_s": sum(r.get("cpu_s") or 0.0 for r in results.values()),
               "wall_s": result.wall_s if result is not None else 0.0}
    write_sweep_report(out_dir / "sweep.html", f"vpsim sweep: {spec.path.name}", rows,
                       list(spec.axes), corners, summary)
    log.info("wrote %s, %s and %s", out_dir / "sweep.csv", out_dir / "patches.csv",
             out_dir / "sweep.html")


def _corners_of(out_dir: Path, run: Run):
    """The patch corners of a run's target: from its own scene folder or a shared one."""
    for folder in (out_dir / "runs" / run.key / "scene",
                   out_dir / "shared" / f"scene-{run.scene_key}" / "scene",
                   out_dir / "shared" / f"plan-{run.plan_key}" / "scene"):
        if (folder / "patches.ply").is_file():
            return patch_corners(folder / "patches.ply")
    return None

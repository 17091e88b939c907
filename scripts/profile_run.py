"""Where every second of a `vpsim run` goes: by stage, and by step inside each stage, with how
many cores each step kept busy.

    python scripts/profile_run.py [TARGET] [--work DIR] [-- EXTRA VPSIM RUN OPTIONS]

Runs ``vpsim run TARGET`` (default: the built-in statue) in a fresh process, then reads the
step times every stage records (wall and CPU seconds, ``vpsim.core.timing``): scene.json,
plan.json, captures.json's summary, summary.json and metrics.json, and each stage's whole
time from vpsim.log. Prints one markdown row per stage and step: wall seconds, CPU seconds,
cores busy (CPU / wall) and the share of the run's wall time; a stage's "other" row is what
its steps do not account for (reading and writing records, imports inside the stage); the
run's own "start-up" row what no stage does. Heads the table with the run's wall time, CPU
seconds, cores busy and peak memory.
Targets (issue 16, 2 cores): the default statue <= 120 s, statue-field <= 240 s.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
from pathlib import Path

from bench_common import vpsim_measured

#: each stage's record of its step times, relative to the run folder, and where in it
RECORDS = {
    "scene": ("scene/scene.json", ()),
    "plan": ("plan/plan.json", ()),
    "fly": ("flight/captures.json", ("summary",)),
    "reconstruct": ("recon/summary.json", ()),
    "evaluate": ("eval/metrics.json", ()),
}


def stage_steps(run_dir: Path, stage: str) -> tuple[dict[str, float], dict[str, float]]:
    """The (wall s, CPU s) of ``stage``'s steps from its record in ``run_dir``."""
    path, keys = RECORDS[stage]
    data = json.loads((run_dir / path).read_text())
    for key in keys:
        data = data[key]
    return data.get("timings_s") or {}, data.get("cpu_s") or {}


def stage_walls(log_text: str) -> dict[str, float]:
    """Each stage's whole wall time (s) from vpsim.log (the last run's, if several)."""
    return {name: float(s) for name, s in re.findall(r"stage (\w+): done in ([\d.]+) s",
                                                     log_text)}


def profile_rows(run_dir: Path, total_s: float) -> list[tuple[str, str, float, float | None]]:
    """(stage, step, wall s, CPU s or None) rows: each stage, then its steps (sub-steps
    "a.b" after their step), then its "other"."""
    walls = stage_walls((run_dir / "vpsim.log").read_text())
    rows: list[tuple[str, str, float, float | None]] = []
    stages_s = 0.0
    for stage in RECORDS:
        wall, cpu = stage_steps(run_dir, stage)
        stage_wall = walls.get(stage, wall.get("total", 0.0))
        stages_s += stage_wall
        rows.append((stage, "", stage_wall, cpu.get("total")))
        steps = [k for k in wall if k != "total"]
        for step in steps:
            rows.append((stage, step, wall[step], cpu.get(step)))
        top = sum(wall[k] for k in steps if "." not in k)
        rows.append((stage, "other", max(0.0, stage_wall - top), None))
    rows.append(("run", "", total_s, None))
    rows.append(("run", "start-up, imports, config", max(0.0, total_s - stages_s), None))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", nargs="?", default=None)
    parser.add_argument("--work", type=Path, default=None)
    args, extra = parser.parse_known_args()  # the rest: options passed on to vpsim run
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-profile-"))
    run_dir = work / "run"
    extra = [a for a in extra if a != "--"]
    target = [args.target] if args.target else []
    cpu_before = os.times()
    measured = vpsim_measured("run", *target, "-o", str(run_dir), *extra)
    cpu_after = os.times()
    cores = os.cpu_count() or 1
    run_cpu = (cpu_after.children_user + cpu_after.children_system
               - cpu_before.children_user - cpu_before.children_system)
    print(f"vpsim run {' '.join(target + extra) or '(the statue)'}: {measured.wall_s:.1f} s "
          f"wall, {run_cpu:.1f} s CPU ({run_cpu / measured.wall_s:.2f} of {cores} cores "
          f"busy), peak RSS {measured.peak_mb:.0f} MB\n")
    print("| stage | step | wall (s) | CPU (s) | cores busy | share of the run |")
    print("|---|---|---|---|---|---|")
    for stage, step, wall, cpu in profile_rows(run_dir, measured.wall_s):
        label = f"**{stage}**" if not step else ""
        name = step if "." not in step else "  ↳ " + step.split(".", 1)[1]
        busy = f"{cpu / wall:.2f}" if cpu is not None and wall > 0.05 else ""
        cpu_text = f"{cpu:.1f}" if cpu is not None else ""
        print(f"| {label} | {name} | {wall:.1f} | {cpu_text} | {busy} | "
              f"{100 * wall / measured.wall_s:.1f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What `vpsim sweep` costs beyond its runs: an N-run Monte Carlo sweep of the small test scene
(tests/data/small_statue.toml: N flight seeds of one plan) on a local Dask cluster, against
one run alone on the same cores.

    python scripts/bench_sweep.py [--work DIR] [--scene FILE] [--runs 8]
                                  [--layouts 1x2 2x1]

A layout WxT is W workers with T cores each (each run pinned to its worker's cores). For each
it prints: one run alone on T cores (wall, and its scene + plan stages), one run of W run at
once without Dask (each on its own T cores: what the machine gives W runs side by side),
the sweep's wall time against N x that run / W (the bound with every run planning for
itself) and against (one plan + N x the rest) / W (the plan made once and reused), the
shared plan job's own time, the engine's overhead per run ((sweep wall - the plan job - the
runs' wall / W) x W / N, and the time a job spends around its subprocess), and the largest
run's peak memory.
Targets (issue 17, 2 cores): the sweep within 10 % of N x one run / parallelism, the reuse
visible, peak memory per worker <= 3 GB, overhead <= 2 s a run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SMALL = ROOT / "tests" / "data" / "small_statue.toml"


def timed(command: list[str], cores: list[int] | None = None) -> tuple[float, float]:
    """(wall s, peak MB) of a fresh process, pinned to ``cores``."""
    return timed_together([command], [cores])[0]


def timed_together(commands: list[list[str]],
                   cores: list[list[int] | None]) -> list[tuple[float, float]]:
    """(wall s, peak MB) of each of several fresh processes run at once, each pinned to its
    cores."""
    def pin(mine: list[int] | None):
        return lambda: os.sched_setaffinity(0, mine) if mine else None
    start = time.perf_counter()
    procs = [subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL,
                              preexec_fn=pin(mine)) for command, mine in zip(commands, cores,
                                                                           strict=True)]
    out = {}
    while len(out) < len(procs):
        pid, status, usage = os.wait4(-1, 0)
        if os.waitstatus_to_exitcode(status) != 0:
            raise subprocess.CalledProcessError(status, commands[0])
        out[pid] = (time.perf_counter() - start, usage.ru_maxrss / 1024)
    return [out[proc.pid] for proc in procs]


def stage_seconds(log: Path) -> dict[str, float]:
    """Each stage's seconds from a run's vpsim.log ("stage X: done in S s")."""
    return {m.group(1): float(m.group(2)) for m in
            re.finditer(r"stage (\w+): done in ([\d.]+) s", log.read_text())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--scene", type=Path, default=SMALL)
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--layouts", nargs="+", default=["1x2", "2x1"])
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-sweep-"))
    cores = sorted(os.sched_getaffinity(0))
    vpsim = [sys.executable, "-m", "vpsim.cli", "-q"]
    print(f"| layout | one run alone (scene + plan) | one run of W at once, no Dask | sweep "
          f"of {args.runs} | N x run of W / W | with the plan reused | shared plan job | "
          "overhead a run (around the subprocess) | largest run's peak |\n" + "|---" * 9
          + "|", flush=True)
    for layout in args.layouts:
        workers, threads = (int(x) for x in layout.split("x"))
        folder = work / layout
        single = folder / "single"
        alone, _ = timed([*vpsim, "run", str(args.scene), "-o", str(single)], cores[:threads])
        # W runs at once without Dask, each on its own cores: what the machine gives W runs
        together = timed_together(
            [[*vpsim, "run", str(args.scene), "-o", str(folder / f"together-{i}"), "--seed",
              str(i)] for i in range(workers)],
            [cores[i * threads:(i + 1) * threads] for i in range(workers)])
        beside = sum(wall for wall, _ in together) / workers
        stages = stage_seconds(single / "vpsim.log")
        upstream = stages.get("scene", 0.0) + stages.get("plan", 0.0)
        spec = folder / "spec.toml"
        spec.write_text(f'base = "{args.scene.resolve().as_posix()}"\nseeds = {args.runs}\n'
                        'seed_keys = ["fly.seed"]\n')
        wall, _ = timed([*vpsim, "sweep", str(spec), "-o", str(folder / "sweep"),
                         "--workers", str(workers), "--threads-per-run", str(threads)])
        results = [json.loads(p.read_text())
                   for p in (folder / "sweep" / "runs").glob("*/result.json")]
        shared = folder / "sweep" / "shared"
        plan_job = sum(sum(stage_seconds(log).values()) for log in shared.glob("*/vpsim.log"))
        # what the sweep took beyond its work: the plan job (which the runs wait for), then
        # the runs shared among the workers
        overhead = (wall - plan_job - sum(r["wall_s"] for r in results) / workers) \
            * workers / len(results)
        around = sum(r["engine_s"] for r in results) / len(results)
        naive = args.runs * beside / workers
        reused = (beside + (args.runs - 1) * (beside - upstream)) / workers
        peak = max(r["peak_mb"] for r in results)
        print(f"| {workers} workers x {threads} cores | {alone:.1f} s ({upstream:.1f} s) | "
              f"{beside:.1f} s | "
              f"{wall:.1f} s | {naive:.1f} s ({100 * wall / naive:.0f} %) | {reused:.1f} s "
              f"({100 * wall / reused:.0f} %) | {plan_job:.1f} s | {overhead:.2f} s "
              f"({around:.2f} s) | {peak:.0f} MB |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark the fly stage on the built-in statue plan at 1000 x 667 (the paper's 3000 x 2000
at 1/3), calm and with the default mild disturbances.

    python scripts/bench_flight.py [--work DIR]

Prints, per run: the whole `vpsim fly` wall time (fresh process), simulated time and the
speed-up over real time (of the whole command, and of the simulation loop alone: physics and
control, without rendering), the time spent rendering, captured / planned viewpoints, and
the median / p90 position and direction errors between planned and actual camera poses.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

from bench_common import vpsim


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-flight-"))
    vpsim("plan", "statue", "-o", str(work / "plan"))
    plan = json.loads((work / "plan" / "plan.json").read_text())
    print(f"statue plan: {plan['n_viewpoints']} viewpoints, camera "
          f"{plan['camera']['width']} x {plan['camera']['height']}")
    print(f"{'run':10} {'wall s':>7} {'sim s':>7} {'x real':>7} {'sim x real':>10} "
          f"{'render s':>8} {'captured':>9} "
          f"{'pos med cm':>10} {'pos p90 cm':>10} {'dir med deg':>11} {'dir p90 deg':>11}")
    for name, extra in (("calm", ["--calm"]), ("default", [])):
        out = work / f"flight-{name}"
        wall = vpsim("fly", str(work / "plan" / "plan.json"), "-o", str(out), *extra)
        record = json.loads((out / "captures.json").read_text())
        s = record["summary"]
        pos, ang = s["position_error_m"], s["direction_error_deg"]
        print(f"{name:10} {wall:7.1f} {s['sim_time_s']:7.1f} {s['sim_time_s'] / wall:7.1f} "
              f"{s['simulation_realtime_factor']:10.1f} {s['render_wall_s']:8.1f} "
              f"{s['n_captured']:>4}/{s['n_planned']:<4} {100 * pos['median']:10.2f} "
              f"{100 * pos['p90']:10.2f} {ang['median']:11.3f} {ang['p90']:11.3f}")
    print(f"image size: {record['camera']['width']} x {record['camera']['height']}; "
          f"peak RSS of the flights: "
          f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

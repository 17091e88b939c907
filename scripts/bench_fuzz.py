"""Hostile MAVLink against the simulated vehicle: 100,000 random and mutated packets from a
second socket while a mission flies (``run_fuzz`` of tests/mavlink/test_sitl_faults.py at
scale), with signing on and off.

    python scripts/bench_fuzz.py [--packets 100000] [--rate 2000] [--seed 0]
                                 [--signing on|off|both] [--fast] [--work DIR]

The mission is the test box's plan (9 viewpoints, about 60 s simulated), flown in real time
by default so that it lasts while the packets arrive (``--fast``: as fast as it can). Prints,
per run: packets sent, by kind; what the vehicle dropped, by reason (its own counts); the
valid ground station's requests (TIMESYNC and PARAM_REQUEST_READ in turn) and answers, the
longest wait for one, and the vehicle heartbeats it got; the vehicle's largest tables; memory
(resident set when the fuzz began and when it ended, and the process's peak); state changes
no valid command asked for; whether the mission was completed; wall time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import trimesh
from bench_common import ROOT, vpsim

sys.path.insert(0, str(ROOT / "tests" / "mavlink"))
from test_sitl_faults import FuzzResult, run_fuzz  # noqa: E402


def box_plan(work: Path) -> Path:
    """The tests' box plan (tests/conftest.py's), made with `vpsim plan`."""
    mesh = work / "box.obj"
    mesh.write_text(trimesh.creation.box((0.8, 0.6, 1.0)).export(file_type="obj"))
    vpsim("plan", str(mesh), "-o", str(work / "plan"), "--patches", "200", "--candidates",
          "120", "--iterations", "1", "--fod", "1,4")
    return work / "plan"


def report(name: str, result: FuzzResult, packets: int) -> None:
    sent = {k: v for k, v in sorted(result.sent.items())}
    print(f"== {name}: {sum(v for k, v in sent.items() if k != 'not_sent'):,} of "
          f"{packets:,} packets sent in {result.send_s:.1f} s")
    print("  sent by kind:    " + ", ".join(f"{k} {v:,}" for k, v in sent.items()))
    print(f"  vehicle read {result.received_datagrams:,} datagrams; dropped by reason: "
          + ", ".join(f"{k} {v:,}" for k, v in sorted(result.dropped.items())))
    print(f"  valid ground station: {result.answered} of {result.asked} requests answered, "
          f"longest wait {result.worst_answer_s:.2f} s; {result.heartbeats} vehicle "
          f"heartbeats received")
    tables = sorted(result.tables.items(), key=lambda kv: -kv[1])[:6]
    print("  largest tables:  " + ", ".join(f"{k} {v}" for k, v in tables))
    print(f"  memory: RSS {result.rss_mb[0]:.0f} MB at the start of the fuzz, "
          f"{result.rss_mb[1]:.0f} MB at its end; peak {result.peak_rss_mb:.0f} MB")
    print(f"  state changes not commanded: {result.violations or 'none'}")
    print(f"  mission completed: {'yes' if result.completed else 'NO'} "
          f"({result.n_captured} of {result.n_planned} captures); wall {result.wall_s:.1f} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--packets", type=int, default=100_000)
    parser.add_argument("--rate", type=float, default=2000.0, help="packets per second")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--signing", choices=("on", "off", "both"), default="both")
    parser.add_argument("--fast", action="store_true",
                        help="fly as fast as it can (default: real time)")
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    if args.packets < 0 or not args.rate > 0:
        parser.error("--packets must be >= 0 and --rate > 0")
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-fuzz-"))
    plan = box_plan(work)
    modes = {"on": [True], "off": [False], "both": [True, False]}[args.signing]
    ok = True
    for k, signing in enumerate(modes):
        start = time.perf_counter()
        result = run_fuzz(plan, work / f"flight-{'signed' if signing else 'unsigned'}",
                          args.packets, args.rate, seed=args.seed + k, signing=signing,
                          realtime=not args.fast, time_limit_s=300.0)
        report(f"signing {'on' if signing else 'off'}, "
               f"{'as fast as it can' if args.fast else 'real time'}, seed {args.seed + k}",
               result, args.packets)
        print(f"  run wall time (vehicle start to flight folder): "
              f"{time.perf_counter() - start:.1f} s")
        ok = ok and result.completed and not result.violations and \
            result.answered == result.asked
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

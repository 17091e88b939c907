"""Benchmark a building-scale mission end to end: the built-in tower (85 x 100 x 180 m) planned,
flown, reconstructed and evaluated for inspection (gamma = 1) and reconstruction (gamma = 2).

    python scripts/bench_building.py [--work DIR] [--scene tower] [--gamma 1 2]
                                     [--dense cpu|off] [--image-scale S]

Each stage runs as its own `vpsim` process (plan, fly, reconstruct, evaluate), so that its wall
time and peak memory are its own. Prints per gamma: the stages' time and memory; the plan (views,
candidates dropped as unflyable, view-graph components); the flight (captured, missed,
unreachable, skipped); the reconstruction (registered, models); and the chain claimed -> flown
-> inspected -> realised with the link that lost the most. Targets (issue 14, 2 cores): gamma = 2
whole run <= 20 min, peak <= 8 GB, 0 missed, 0 unreachable, >= 95 % registered, realised within
5 points of the flown claim; gamma = 1 <= 10 min, 0 missed, inspected within 2 points of the
flown claim.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from bench_common import Measured, vpsim_measured

from vpsim.core.records import CapturesRecord, MetricsRecord, PlanRecord, ReconSummary


def run_stages(work: Path, scene: str, gamma: int, dense: str,
               image_scale: str | None) -> dict[str, Measured]:
    """Plan, fly, reconstruct and evaluate ``scene`` with ``gamma`` into ``work``."""
    scale = ["--image-scale", image_scale] if image_scale else []
    return {
        "plan": vpsim_measured("plan", scene, "--gamma", str(gamma), "-o", str(work / "plan")),
        "fly": vpsim_measured("fly", str(work / "plan"), "-o", str(work / "flight"), *scale),
        "reconstruct": vpsim_measured("reconstruct", str(work / "flight"), "-o",
                                      str(work / "recon"), "--dense", dense, check=False),
        "evaluate": vpsim_measured("evaluate", str(work / "plan"), str(work / "recon"), "-o",
                                   str(work / "eval")),
    }


def report(work: Path, gamma: int, stages: dict[str, Measured]) -> None:
    """Print one gamma's figures from its records."""
    plan = PlanRecord.read(work / "plan")
    flight = CapturesRecord.read(work / "flight")
    recon = ReconSummary.read(work / "recon")
    m = MetricsRecord.read(work / "eval")
    total = sum(s.wall_s for s in stages.values())
    peak = max(s.peak_mb for s in stages.values())
    print(f"gamma = {gamma}: {total / 60:.1f} min wall, peak {peak:.0f} MB")
    for name, s in stages.items():
        failed = f" (exit {s.returncode})" if s.returncode else ""
        print(f"  {name:12} {s.wall_s:7.1f} s {s.peak_mb:7.0f} MB{failed}")
    details = plan.details or {}
    graph = plan.view_graph or {}
    print(f"  plan: {plan.n_viewpoints} views of {plan.n_candidates} candidates, claimed "
          f"{100 * plan.coverage:.1f} %; unflyable candidates {details.get('flyability')}; "
          f"view graph {graph.get('n_components')} component(s)")
    s = flight.summary
    unreachable = sum("unreachable" in x["reason"] for x in flight.missed)
    print(f"  flight: {s['n_captured']} of {s['n_planned']} captured, "
          f"{s['n_missed'] - unreachable} missed, {unreachable} unreachable, "
          f"{s['n_skipped']} skipped; {s['sim_time_s'] / 60:.1f} min simulated")
    print(f"  reconstruction: {recon.registered} of {recon.n_images} registered, models "
          f"{recon.models}, failure {recon.failure}")
    chain = [("claimed", m.claimed_coverage), ("flown", m.flown_claimed_coverage),
             ("inspected", m.inspected_coverage), ("realised", m.realised_coverage)]
    print("  chain: " + " -> ".join(f"{name} {100 * v:.1f} %" for name, v in chain
                                     if v is not None))
    print(f"  completeness {100 * m.completeness:.1f} %; patches lost per link: "
          f"{(m.inspection or {}).get('lost')}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--scene", default="tower")
    parser.add_argument("--gamma", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--dense", default="cpu")
    parser.add_argument("--image-scale", default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-building-"))
    for gamma in args.gamma:
        folder = work / f"gamma{gamma}"
        report(folder, gamma, run_stages(folder, args.scene, gamma, args.dense,
                                         args.image_scale))
    return 0


if __name__ == "__main__":
    sys.exit(main())

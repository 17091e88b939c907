"""Benchmark the set multi-cover solvers on the built-in scenes.

For each scene (statue, tower, statue-field) the plan's candidates and visibility matrix are
built once with ``vpsim plan NAME -o DIR`` (the plain paper cover, so nothing else runs); then
on exactly those candidates it compares the greedy (Algorithm 3), the greedy + improvement
and the ILP (HiGHS, warm-started with the improved cover), without and with the
triangulation angle, each before and after the view-graph repair. Gaps are to the LP
relaxation of the plain multi-cover over all candidates, a lower bound for both rules.

    python scripts/bench_cover.py [--out runs/bench_cover] [--scenes statue tower ...]
                                  [--ilp-time-limit 60] [--rounds 300] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import ROOT, vpsim  # noqa: E402

from vpsim.plan.cover import CoverProblem  # noqa: E402
from vpsim.plan.greedy import greedy_cover  # noqa: E402
from vpsim.plan.ilp import ilp_multicover  # noqa: E402
from vpsim.plan.local_search import improve_cover  # noqa: E402
from vpsim.plan.pairs import PairRule  # noqa: E402
from vpsim.plan.stage import load_visibility  # noqa: E402
from vpsim.plan.viewgraph import connect_views, view_graph  # noqa: E402
from vpsim.scene.stage import load_scene  # noqa: E402

log = logging.getLogger("bench_cover")

SCENES = ("statue", "tower", "statue-field")
COLUMNS = ("scene", "rule", "solver", "views", "time_s", "gap_lp", "status", "mip_gap",
           "graph_comp", "views_graph", "graph_s")


def build(scene: str, out: Path) -> float:
    """Candidates and visibility of ``scene`` in ``out`` (skipped when current); wall time."""
    return vpsim("plan", scene, "-o", str(out), "--triangulation-angle", "off",
                 "--view-graph-k", "off", "--no-improve")


def bench_scene(scene: str, out: Path, args: argparse.Namespace) -> list[dict]:
    build_s = build(scene, out)
    plan = json.loads((out / "plan.json").read_text())
    gamma = int(plan["gamma"])
    visibility = load_visibility(out / "visibility.npz")
    with np.load(out / "candidates.npz") as cands:
        positions = cands["positions"]
    centroids = load_scene(out / "scene").patch_centroids
    log.info("%s: %d candidates x %d patches, nnz %d, gamma %d (built in %.0f s)", scene,
             *visibility.shape, visibility.nnz, gamma, build_s)
    rows_out: list[dict] = []
    lp_all: float | None = None
    for rule_name in ("views", "triangulation"):
        if rule_name == "triangulation" and gamma < 2:
            continue  # the rule is for reconstruction (gamma >= 2)
        start = time.perf_counter()
        rule = PairRule.from_geometry(visibility, positions, centroids, args.angle)
        # as the planner does: the graph counts shared patches at usable angles when the
        # plan has the rule, any shared patch when it has not
        problem = CoverProblem(visibility, gamma, rule if rule_name != "views" else None)
        setup_s = time.perf_counter() - start
        t = time.perf_counter()
        greedy = greedy_cover(problem).selected
        greedy_s = time.perf_counter() - t + setup_s
        t = time.perf_counter()
        improved, stats = improve_cover(problem, greedy, args.rounds, 600.0, seed=0)
        improve_s = time.perf_counter() - t
        t = time.perf_counter()
        ilp = ilp_multicover(problem, improved, args.ilp_time_limit, prefer=stats.visited)
        ilp_s = time.perf_counter() - t
        lp = ilp.model.get("plain_lp_bound")
        lp_all = lp if rule_name == "views" else lp_all
        for solver, rows, seconds in (("greedy", greedy, greedy_s),
                                      ("greedy+improve", improved, greedy_s + improve_s),
                                      ("ilp", ilp.selected, greedy_s + improve_s + ilp_s)):
            assert problem.feasible(rows), (scene, rule_name, solver)
            t = time.perf_counter()
            before = view_graph(problem, rows, args.k)
            after = connect_views(problem, rows, args.k) if gamma >= 2 else before
            graph_s = time.perf_counter() - t
            row = {"scene": scene, "rule": rule_name, "solver": solver, "views": len(rows),
                   "time_s": seconds, "lp_bound": lp,
                   "gap_lp": (len(rows) - lp) / lp if lp else None,
                   "status": _status(ilp) if solver == "ilp" else "-",
                   "mip_gap": ilp.mip_gap if solver == "ilp" else None,
                   "dual_bound": ilp.dual_bound if solver == "ilp" else None,
                   "graph_comp": before.n_components, "views_graph": len(after.rows),
                   "graph_connected": after.connected, "graph_s": graph_s,
                   "model": ilp.model if solver == "ilp" else None,
                   "improve": stats.to_json() if solver != "greedy" else None}
            rows_out.append(row)
            log.info("%s", _line(row))
    return rows_out


def _status(ilp) -> str:
    """The ILP's status, with the pool size when it solved a pool of the candidates."""
    pool = ilp.model.get("pool")
    return ilp.status if pool is None else f"{ilp.status} (pool {pool})"


PERCENT = ("gap_lp", "mip_gap")


def _fmt(value, width: int, percent: bool = False) -> str:
    if value is None:
        text = "-"
    elif isinstance(value, float):
        text = f"{value:.1%}" if percent else f"{value:.1f}"
    else:
        text = str(value)
    return text.rjust(width)


WIDTHS = {"scene": 13, "rule": 13, "solver": 15, "views": 5, "time_s": 7, "gap_lp": 7,
          "status": 18, "mip_gap": 7, "graph_comp": 10, "views_graph": 11, "graph_s": 7}


def _line(row: dict) -> str:
    return " ".join(_fmt(row.get(c), WIDTHS[c], c in PERCENT)
                    if c not in ("scene", "rule", "solver", "status")
                    else str(row.get(c)).ljust(WIDTHS[c]) for c in COLUMNS)


def table(rows: list[dict]) -> str:
    head = " ".join(c.ljust(WIDTHS[c]) if c in ("scene", "rule", "solver", "status")
                    else c.rjust(WIDTHS[c]) for c in COLUMNS)
    return "\n".join([head, "-" * len(head), *(_line(r) for r in rows)])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_cover")
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    parser.add_argument("--ilp-time-limit", type=float, default=60.0)
    parser.add_argument("--rounds", type=int, default=300, help="improvement rounds")
    parser.add_argument("--angle", type=float, nargs=2, default=(5.0, 40.0), metavar=("LO", "HI"))
    parser.add_argument("--k", type=int, default=10, help="view graph: shared patches")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    rows: list[dict] = []
    for scene in args.scenes:
        rows += bench_scene(scene, args.out / scene, args)
    print(table(rows))
    print("views: selected viewpoints; time_s: cumulative (greedy, + improvement, + ILP); "
          "gap_lp: to the plain LP relaxation over all candidates (a lower bound for both "
          "rules); mip_gap: HiGHS's gap on the model it solved (with the rule: a pool of the "
          "candidates, so 'optimal' there is optimal on the pool only); graph_comp: "
          "view-graph components before the repair; views_graph: views after it "
          f"(k = {args.k}, angles {args.angle[0]:g}-{args.angle[1]:g} deg; gamma = 1: no "
          "repair)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reproduce the paper's Tables III and IV: all three methods on the built-in tower (Table I's
four settings, gamma = 1) and statue (Table II's two settings, gamma = 2), over several seeds.

    python scripts/bench_paper_tables.py [--seeds 5] [--work DIR] [--json FILE]
                                         [--scenes tower statue] [--default-scenes ...]
                                         [--tuned-values 5]

Prints n_res and delta (mean +- sd) per method in the paper's layout, the share of coverable
patches each method covers, the time split (candidates, visibility, cover), the visibility
throughput (viewpoint x patch pairs per second), the headline run (`vpsim plan statue`,
whole stage, in a fresh process) with its wall time and peak memory, and the default planner
(triangulation rule, view graph, improvement) with every method on the built-in scenes, its
cover split into the iterations' greedy covers, the improvement and the view graph.

The baselines tuned: for each setting, `vpsim sweep` (a planner-only sweep, until = "plan")
plans the offset baseline at --tuned-values offset distances across the FOD range and the view
sphere at as many radii from the target's enclosing radius + FOD min to + FOD max; the best
tuned baseline is the fewest views among those within 0.5 points of the sampling planner's
coverage (else the highest coverage), set beside the paper's defaults.

"Coverable" (for one setting): a patch seen by >= gamma viewpoints among all candidates that
all methods and seeds generated for that setting, under the same visibility model.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import vpsim  # noqa: E402

from vpsim.core.settings import apply_variant, load_scene_file  # noqa: E402
from vpsim.plan.cover import patch_counts  # noqa: E402
from vpsim.plan.greedy import greedy_multicover  # noqa: E402
from vpsim.plan.stage import load_visibility, run_plan  # noqa: E402
from vpsim.scene.stage import build_scene  # noqa: E402

TABLES = {
    "tower": ["50m-90deg", "50m-80deg", "100m-90deg", "100m-80deg"],  # Table I -> III
    "statue": ["5m-80deg", "5m-70deg"],  # Table II -> IV
}
PAPER = {  # (n_res, delta %) for Sampling, Offset, SPH
    ("tower", "50m-90deg"): [(37, 100), (74, 99.9), (82, 55.2)],
    ("tower", "50m-80deg"): [(45, 100), (92, 99.8), (92, 54.0)],
    ("tower", "100m-90deg"): [(13, 100), (22, 100), (46, 94.7)],
    ("tower", "100m-80deg"): [(22, 100), (35, 99.4), (51, 89.6)],
    ("statue", "5m-80deg"): [(13, 100), (25, 100), (16, 99.8)],
    ("statue", "5m-70deg"): [(19, 100), (32, 99.4), (19, 99.4)],
}
METHODS = ("sampling", "offset", "sphere")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--work", type=Path, default=None, help="folder for the runs")
    parser.add_argument("--json", type=Path, default=None, help="also write results here")
    parser.add_argument("--scenes", nargs="*", default=list(TABLES),
                        help="scenes of the paper's tables (none: skip the tables)")
    parser.add_argument("--default-scenes", nargs="*", default=list(DEFAULT_SCENES),
                        help="built-in scenes planned with the default planner")
    parser.add_argument("--tuned-values", type=int, default=5,
                        help="settings of each baseline's one parameter swept (0: none)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-bench-"))
    results = {"headline": headline(work / "headline"),
               "default_planner": default_planner(work / "default", args.default_scenes),
               "settings": []}
    for scene_name in args.scenes:
        scene_file = load_scene_file(ROOT / "scenes" / f"{scene_name}.toml")
        scene_json = build_scene(scene_file.mesh, work / scene_name / "scene", scene_file.scene,
                                 scene_file.name)
        for variant in TABLES[scene_name]:
            camera, base = apply_variant(scene_file, variant)
            runs = []
            for method in METHODS:
                seeds = range(args.seeds) if method == "sampling" else [0]
                for seed in seeds:
                    # the paper's algorithm: plain gamma count, greedy alone, no view graph
                    settings = base.__class__(**{**base.__dict__, **PAPER, "method": method,
                                                 "seed": seed})
                    out = work / scene_name / variant / f"{method}-{seed}"
                    start = time.perf_counter()
                    plan_json = run_plan(scene_json.parent, out, camera, settings)
                    wall = time.perf_counter() - start
                    plan = json.loads(plan_json.read_text())
                    runs.append({"method": method, "seed": seed, "dir": out, "wall_s": wall,
                                 "plan": plan})
            summary = summarise(scene_name, variant, base.gamma, runs)
            if args.tuned_values:
                summary["tuned"] = tuned_baselines(work / scene_name / variant / "tuned",
                                                   scene_file, variant, runs,
                                                   summary["rows"]["sampling"]["delta"][0],
                                                   args.tuned_values)
            results["settings"].append(summary)
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print_tables(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


PAPER = {"triangulation_angle_deg": None, "view_graph_min_shared": None, "improve": False}
DEFAULT_SCENES = ("statue", "statue-field", "tower")


def headline(out: Path) -> dict:
    """`vpsim plan statue` as a user runs it: a fresh process, scene and plan stages."""
    wall = vpsim("plan", "statue", "-o", str(out))
    plan = json.loads((out / "plan.json").read_text())
    scene = json.loads((out / "scene" / "scene.json").read_text())
    return {"wall_s": wall, "plan_s": plan["timings_s"]["total"],
            "timings_s": plan["timings_s"], "n_viewpoints": plan["n_viewpoints"],
            "coverage": plan["coverage"], "n_patches": plan["scene"]["n_patches"],
            "pairs_per_s": plan["visibility_pairs_per_s"],
            "patch_quality": {k: scene["patches"][k] for k in
                              ("area_cv", "min_angle_deg", "mean_min_angle_deg")},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}


def default_planner(work: Path, scenes: list[str]) -> list[dict]:
    """`vpsim plan NAME --method M` with the default planner, each in a fresh process, one
    folder per scene (its scene stage runs once, with the first method)."""
    rows = []
    for name in scenes:
        for method in METHODS:
            wall = vpsim("plan", name, "-o", str(work / name), "--method", method)
            plan = json.loads((work / name / "plan.json").read_text())
            cover = plan["details"]["cover"]
            rows.append({"scene": name, "method": method, "wall_s": wall,
                         "n_candidates": plan["n_candidates"],
                         "n_viewpoints": plan["n_viewpoints"],
                         "greedy_count": cover["greedy_count"], "coverage": plan["coverage"],
                         "timings_s": plan["timings_s"], "cover_times_s": cover["times_s"],
                         "improve": cover["improve"]})
    return rows


def tuned_baselines(work: Path, scene_file, variant: str, runs: list[dict],
                    sampling_delta: float, values: int) -> dict:
    """The offset and view-sphere baselines swept over their one parameter by `vpsim sweep`
    (planner only): per method every (value, n_res, delta) and the best tuned one."""
    camera, base = apply_variant(scene_file, variant)
    plan = dataclasses.replace(base, **PAPER)
    work.mkdir(parents=True, exist_ok=True)
    config = dataclasses.replace(scene_file, camera=camera, plan=plan).to_json(work)
    (work / "config.json").write_text(json.dumps(config))
    sphere = next(r for r in runs if r["method"] == "sphere")["plan"]
    enclosing = sphere["details"]["sphere_radius_m"] - plan.fod_min_m
    grids = {
        "offset": ("offset_distance_m", np.linspace(plan.fod_min_m, plan.fod_max_m, values)),
        "sphere": ("sphere_radius_m", enclosing + np.linspace(plan.fod_min_m, plan.fod_max_m,
                                                              values)),
    }
    out = {}
    for method, (key, grid) in grids.items():
        spec = work / f"{method}.toml"
        listed = ", ".join(f"{v:.4g}" for v in grid)
        spec.write_text(f'base = "config.json"\nuntil = "plan"\n[axes]\n'
                        f'"plan.method" = ["{method}"]\n"plan.{key}" = [{listed}]\n')
        # plans are single-threaded: a worker a core
        vpsim("sweep", str(spec), "-o", str(work / method), "--workers",
              str(len(os.sched_getaffinity(0))), "--threads-per-run", "1")
        with open(work / method / "sweep.csv", newline="") as handle:
            rows = [{"value": float(r[f"plan.{key}"]), "n_res": int(r["n_views"]),
                     "delta": float(r["plan_coverage"])} for r in csv.DictReader(handle)
                    if r["status"] == "ok"]
        close = [r for r in rows if r["delta"] >= sampling_delta - 0.005]
        best = (min(close, key=lambda r: (r["n_res"], -r["delta"])) if close
                else max(rows, key=lambda r: (r["delta"], -r["n_res"])))
        out[method] = {"parameter": key, "rows": rows, "best": best,
                       "matches_sampling": bool(close)}
    return out


def summarise(scene_name: str, variant: str, gamma: int, runs: list[dict]) -> dict:
    for r in runs:
        r["visibility"] = load_visibility(r["dir"] / "visibility.npz")
    counts = sum(patch_counts(r["visibility"]) for r in runs)
    coverable = counts >= gamma
    # patches every method can cover: n_res on these compares methods at equal coverage
    common = np.logical_and.reduce([
        np.logical_or.reduce([patch_counts(r["visibility"]) >= gamma for r in runs
                              if r["method"] == m]) for m in METHODS])
    rows = {}
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        n_res = np.array([r["plan"]["n_viewpoints"] for r in mine], float)
        delta = np.array([r["plan"]["coverage"] for r in mine], float)
        of_coverable = []
        for r in mine:
            covered = np.asarray(r["plan"]["patch_counts"]) >= gamma
            of_coverable.append(covered[coverable].mean() if coverable.any() else 0.0)
        n_common = np.array([len(greedy_multicover(r["visibility"][:, common], gamma).selected)
                             for r in mine], float)
        t = {k: float(np.mean([r["plan"]["timings_s"][k] for r in mine]))
             for k in ("candidates", "visibility", "cover", "total")}
        pairs = float(np.mean([r["plan"]["visibility_pairs_per_s"] or 0 for r in mine]))
        rows[method] = {"n_res": [n_res.mean(), n_res.std()], "delta": [delta.mean(), delta.std()],
                        "n_res_common": [n_common.mean(), n_common.std()],
                        "of_coverable": [float(np.mean(of_coverable)),
                                         float(np.std(of_coverable))],
                        "timings_s": t, "pairs_per_s": pairs,
                        "n_candidates": float(np.mean([r["plan"]["n_candidates"] for r in mine])),
                        "runs": len(mine)}
    for r in runs:
        del r["visibility"]
    return {"scene": scene_name, "variant": variant, "gamma": gamma,
            "n_patches": int(len(counts)), "coverable": float(coverable.mean()),
            "common": float(common.mean()), "rows": rows,
            "paper": PAPER.get((scene_name, variant))}


def print_tables(results: dict) -> None:
    h = results["headline"]
    print("Headline: vpsim plan statue (fresh process, scene + plan stages)")
    print(f"  wall {h['wall_s']:.1f} s, plan stage {h['plan_s']:.2f} s "
          f"(candidates {h['timings_s']['candidates']:.2f}, visibility "
          f"{h['timings_s']['visibility']:.2f}, cover {h['timings_s']['cover']:.2f}); "
          f"{h['pairs_per_s'] / 1e6:.1f} M pairs/s; {h['n_viewpoints']} viewpoints, "
          f"coverage {100 * h['coverage']:.1f} % of {h['n_patches']} patches; "
          f"peak RSS {h['peak_rss_mb']:.0f} MB; patches: area CV "
          f"{h['patch_quality']['area_cv']:.3f}, min angle "
          f"{h['patch_quality']['min_angle_deg']:.1f} deg")
    print()
    print("Default planner (5-40 deg pairs, view graph k = 10, improvement), fresh processes")
    print(f"{'scene':12} {'method':9} {'cands':>6} {'cand s':>7} {'vis s':>6} {'cover s':>7} "
          f"{'iter s':>6} {'impr s':>6} {'graph s':>7} {'plan s':>7} {'views':>9} {'cov %':>6}")
    for r in results["default_planner"]:
        t, c = r["timings_s"], r["cover_times_s"]
        print(f"{r['scene']:12} {r['method']:9} {r['n_candidates']:6d} {t['candidates']:7.2f} "
              f"{t['visibility']:6.2f} {t['cover']:7.2f} {c.get('iterations', 0):6.2f} "
              f"{c.get('improve', 0):6.2f} {c.get('view_graph', 0):7.2f} {t['total']:7.2f} "
              f"{r['greedy_count']:>4}->{r['n_viewpoints']:<4} {100 * r['coverage']:6.1f}")
    print("iter s: the sampling iterations' greedy covers (problems included); views: greedy ->"
          " final (after the improvement and the view graph)")
    print()
    header = (f"{'scene':7} {'setting':11} {'cov.':>6} | " + " | ".join(
        f"{m:^29}" for m in ("Sampling", "Offset", "SPH")) + " | paper (S / O / SPH)")
    print(header)
    print(f"{'':7} {'':11} {'':>6} | " + " | ".join(
        f"{'n_res':^11} {'delta %':^8} {'cov %':^8}" for _ in METHODS) + " |")
    for s in results["settings"]:
        cells = []
        for m in METHODS:
            r = s["rows"][m]
            cells.append(f"{r['n_res'][0]:5.1f}±{r['n_res'][1]:<4.1f} "
                         f"{100 * r['delta'][0]:7.2f}  {100 * r['of_coverable'][0]:7.2f} ")
        paper = " / ".join(f"{n} ({d}%)" for n, d in s["paper"]) if s["paper"] else ""
        print(f"{s['scene']:7} {s['variant']:11} {100 * s['coverable']:5.1f}% | "
              + " | ".join(cells) + f" | {paper}")
    print()
    print("cov.: share of patches coverable by the pooled candidates of all methods and seeds;")
    print("cov %: share of those coverable patches that the method's plan covers >= gamma times.")
    print()
    print(f"{'scene':7} {'setting':11} {'method':9} {'cands':>6} {'candidates s':>12} "
          f"{'visibility s':>12} {'cover s':>8} {'total s':>8} {'M pairs/s':>10}")
    for s in results["settings"]:
        for m in METHODS:
            r = s["rows"][m]
            t = r["timings_s"]
            print(f"{s['scene']:7} {s['variant']:11} {m:9} {r['n_candidates']:6.0f} "
                  f"{t['candidates']:12.2f} {t['visibility']:12.2f} {t['cover']:8.2f} "
                  f"{t['total']:8.2f} {r['pairs_per_s'] / 1e6:10.1f}")
    print()
    print("At equal coverage: n_res to cover the patches that every method can cover")
    print(f"{'scene':7} {'setting':11} {'common':>7} | " + " | ".join(f"{m:^11}" for m in METHODS))
    for s in results["settings"]:
        cells = [f"{s['rows'][m]['n_res_common'][0]:5.1f}±{s['rows'][m]['n_res_common'][1]:<4.1f}"
                 for m in METHODS]
        print(f"{s['scene']:7} {s['variant']:11} {100 * s['common']:6.1f}% | " + " | ".join(cells))
    print()
    for s in results["settings"]:
        sm = s["rows"]["sampling"]["n_res"][0]
        fewer = [100 * (1 - sm / s["rows"][m]["n_res"][0]) if s["rows"][m]["n_res"][0] else 0
                 for m in ("offset", "sphere")]
        sc = s["rows"]["sampling"]["n_res_common"][0]
        common = [100 * (1 - sc / s["rows"][m]["n_res_common"][0])
                  if s["rows"][m]["n_res_common"][0] else 0 for m in ("offset", "sphere")]
        print(f"{s['scene']} {s['variant']}: sampling needs {fewer[0]:.1f} % / {fewer[1]:.1f} % "
              f"fewer viewpoints than offset / view sphere ({common[0]:.1f} % / {common[1]:.1f} "
              f"% at equal coverage)")
    tuned = [s for s in results["settings"] if "tuned" in s]
    if tuned:
        print("\nTuned baselines (vpsim sweep over the offset distance / the sphere radius): "
              "n_res (delta %) of the paper's default and of the best tuned value")
        print(f"{'scene':7} {'setting':11} | {'sampling':>15} | {'offset default':>15} "
              f"{'offset tuned':>24} | {'sphere default':>15} {'sphere tuned':>24}")
        for s in tuned:
            cells = [_n_delta(s["rows"]["sampling"]["n_res"][0], s["rows"]["sampling"]["delta"][0])]
            for method in ("offset", "sphere"):
                r, best = s["rows"][method], s["tuned"][method]["best"]
                mark = "" if s["tuned"][method]["matches_sampling"] else "*"
                cells.append(f"{_n_delta(r['n_res'][0], r['delta'][0])} "
                             f"{_n_delta(best['n_res'], best['delta'])} at {best['value']:.2f} m"
                             f"{mark}")
            print(f"{s['scene']:7} {s['variant']:11} | " + " | ".join(cells))
        print("*: no tuned value reaches the sampling planner's coverage - 0.5 points; the "
              "highest coverage shown")
    print(f"\npeak RSS of the benchmark process: {results['peak_rss_mb']:.0f} MB")


def _n_delta(n: float, delta: float) -> str:
    return f"{n:5.1f} ({100 * delta:5.1f} %)"


if __name__ == "__main__":
    sys.exit(main())

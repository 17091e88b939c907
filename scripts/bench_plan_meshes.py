"""Plan-stage time on third-party-like meshes, built in code: every method, a fresh process.

Each mesh is written to the work folder, then ``vpsim plan MESH -o DIR --height 1.6
--patches N --method M`` (statue settings) runs for each method on the same folder (the scene
stage runs once, with the first method). The table gives the plan stage's split (candidates,
visibility, cover) from plan.json, the whole command's wall time and the process's peak
memory (of the scene stage too, where it ran).

    python scripts/bench_plan_meshes.py [--work DIR] [--meshes torus-knot blob ...]
                                        [--methods sampling offset sphere] [--json FILE]

Meshes (from tests/mesh_builders.py; scaled to 1.6 m by ``--height``): ``torus-knot`` (a
(2, 3) knot tube, 9.6k faces), ``blob`` (a noisy sphere, 20k faces), ``gear`` (an upright spur
gear with a bore, from manifold3d), ``soup`` (the blob with every face's vertices apart, as a
textured mesh's UV seams leave it: not watertight to the planner), ``parts`` (a figure of 12
overlapping closed pieces, as a convex decomposition leaves it), ``site`` (a 100 m site of 400
boxes and 300 loose panels and ground pieces, planned in metres with Table I's settings:
gamma 1, FOD 1-100 m, 90 deg, 20 mm) and ``sphere-500k`` (a noisy 500k-face sphere planned at
10,000 patches; not in the default set).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import ROOT  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))
from mesh_builders import (  # noqa: E402
    blob,
    gear,
    overlapping_pieces,
    seam_soup,
    site_soup,
    sphere_500k,
    torus_knot,
)

log = logging.getLogger("bench_plan_meshes")

METHODS = ("sampling", "offset", "sphere")
STATUE = ("--height", "1.6")
TABLE_I = ("--scale", "1", "--gamma", "1", "--fod", "1,100", "--max-incidence", "90",
           "--focal-35mm", "20")
MESHES: dict[str, tuple[Callable[[], trimesh.Trimesh], int, tuple[str, ...]]] = {
    "torus-knot": (torus_knot, 2500, STATUE), "blob": (blob, 2500, STATUE),
    "gear": (gear, 2500, STATUE), "soup": (seam_soup, 2500, STATUE),
    "parts": (overlapping_pieces, 2500, STATUE),
    "site": (lambda: site_soup(n_boxes=400, n_triangles=300), 2500, TABLE_I),
    "sphere-500k": (sphere_500k, 10_000, STATUE)}
DEFAULT = ("torus-knot", "blob", "gear", "soup", "parts", "site")


def run_plan(mesh: Path, out: Path, method: str, patches: int, options: tuple[str, ...]
             ) -> dict:
    """One ``vpsim plan`` in a fresh process: its wall time, peak RSS and plan.json."""
    command = [sys.executable, "-m", "vpsim.cli", "-q", "plan", str(mesh), "-o", str(out),
               *options, "--patches", str(patches), "--method", method]
    start = time.perf_counter()
    child = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - start
    if status != 0:
        raise RuntimeError(f"{' '.join(command)} exited with status {status}")
    plan = json.loads((out / "plan.json").read_text())
    (out / f"plan-{method}.json").write_text(json.dumps(plan))
    timings = plan["timings_s"]
    return {"method": method, "wall_s": wall, "peak_rss_mb": usage.ru_maxrss / 1024,
            "n_patches": plan["scene"]["n_patches"], "n_candidates": plan["n_candidates"],
            "n_viewpoints": plan["n_viewpoints"], "coverage": plan["coverage"],
            **{f"{k}_s": timings[k] for k in ("candidates", "visibility", "cover", "total")},
            "cover_times_s": plan["details"]["cover"]["times_s"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_plan_meshes")
    parser.add_argument("--meshes", nargs="+", default=list(DEFAULT), choices=list(MESHES))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    rows = []
    for name in args.meshes:
        build, patches, options = MESHES[name]
        folder = args.work / name
        folder.mkdir(parents=True, exist_ok=True)
        mesh_path = folder / f"{name}.ply"
        mesh = build()
        mesh.export(mesh_path)
        log.info("%s: %d faces, watertight %s", name, len(mesh.faces), mesh.is_watertight)
        for method in args.methods:
            row = {"mesh": name, "faces": len(mesh.faces),
                   **run_plan(mesh_path, folder / "run", method, patches, options)}
            rows.append(row)
            log.info("%s %s: plan %.2f s (candidates %.2f, visibility %.2f, cover %.2f), "
                     "%d views, coverage %.3f, peak %.0f MB", name, method, row["total_s"],
                     row["candidates_s"], row["visibility_s"], row["cover_s"],
                     row["n_viewpoints"], row["coverage"], row["peak_rss_mb"])
    print(f"{'mesh':12} {'faces':>7} {'method':9} {'patches':>7} {'cands':>6} {'cand s':>7} "
          f"{'vis s':>6} {'cover s':>7} {'plan s':>7} {'wall s':>7} {'views':>5} "
          f"{'cov %':>6} {'peak MB':>7}")
    for r in rows:
        print(f"{r['mesh']:12} {r['faces']:7d} {r['method']:9} {r['n_patches']:7d} "
              f"{r['n_candidates']:6d} {r['candidates_s']:7.2f} {r['visibility_s']:6.2f} "
              f"{r['cover_s']:7.2f} {r['total_s']:7.2f} {r['wall_s']:7.1f} "
              f"{r['n_viewpoints']:5d} {100 * r['coverage']:6.1f} {r['peak_rss_mb']:7.0f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Scene-stage figures on meshes unlike the built-in scenes (built in code by
tests/mesh_builders.py) and on the built-in ones: which path the patches took, what was
hidden, patch quality, the patches' distance to the target, the time split and peak memory.
Each mesh in a fresh process.

    python scripts/bench_scene_meshes.py [--work DIR] [--meshes NAME ...] [--patches N]
                                         [--json FILE]

Meshes: ``site`` (2,000 parts on a 100 m site: 1,200 closed boxes, overlapping where they
fall, and 800 loose panels and ground pieces), ``site-large`` (25,000 parts, 113k faces on
124 m, Y-up, like a downloaded site model), ``pieces`` (a 1.6 m figure as 80 overlapping convex
pieces), ``multi-scale`` (a coarse block, a fine sphere and a cylinder: faces 1,000x apart),
``boxes`` (two overlapping closed boxes), ``sphere-300k`` (a 300k-face sphere), and the
built-in ``statue`` and ``tower``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

BUILT_IN = {"statue": "statue.toml", "tower": "tower.toml"}
MESHES = ("site", "site-large", "pieces", "multi-scale", "boxes", "sphere-300k", *BUILT_IN)


def write_mesh(name: str, folder: Path) -> tuple[Path, dict]:
    """The mesh file for ``name`` in ``folder`` and the scene settings it needs."""
    import trimesh
    from mesh_builders import (
        convex_pieces_figure,
        multi_scale_parts,
        overlapping_boxes,
        site_soup,
        subdivided_sphere,
    )

    settings: dict = {}
    if name == "site":
        mesh = site_soup()
    elif name == "site-large":
        mesh = site_soup(n_boxes=8000, n_triangles=17000, size=124.0)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))
        settings["up"] = "y"
    elif name == "pieces":
        mesh = convex_pieces_figure()
    elif name == "multi-scale":
        mesh = multi_scale_parts()
    elif name == "boxes":
        mesh = overlapping_boxes()[0]
    elif name == "sphere-300k":
        mesh = subdivided_sphere(300_000)
    else:
        raise ValueError(name)
    path = folder / f"{name}.{'obj' if settings.get('up') == 'y' else 'ply'}"
    mesh.export(path)
    return path, settings


def run_one(name: str, work: Path, patches: int | None) -> dict:
    """Build one scene (this process) and return its figures."""
    from vpsim.core.settings import SceneSettings, load_scene_file
    from vpsim.scene.stage import build_scene

    folder = work / name
    folder.mkdir(parents=True, exist_ok=True)
    if name in BUILT_IN:
        scene_file = load_scene_file(ROOT / "scenes" / BUILT_IN[name])
        path, settings = scene_file.mesh, scene_file.scene
        if patches:
            settings = dataclasses.replace(settings, patches=patches)
    else:
        path, extra = write_mesh(name, folder)
        settings = SceneSettings(patches=patches or 2500, **extra)
    start = time.perf_counter()
    info = json.loads(build_scene(path, folder / "scene", settings).read_text())
    wall = time.perf_counter() - start
    p, hidden = info["patches"], info["hidden"]
    return {
        "mesh": name, "faces": info["repaired_faces"], "hidden_faces": hidden["n_faces"],
        "hidden_area_share": hidden["area_m2"] / max(info["target"]["area_m2"]
                                                     + hidden["area_m2"], 1e-12),
        "path": p["path"], "requested": p["requested"], "patches": p["n_patches"],
        "area_cv": p["area_cv"], "mean_min_angle_deg": p["mean_min_angle_deg"],
        "sliver_share": p["sliver_share"], "edge_m": p["edge_length_m"],
        "distance_m": p["distance_to_target_m"], "render_faces": info["render"]["n_faces"],
        "timings_s": info["timings_s"], "wall_s": wall,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--meshes", nargs="*", default=list(MESHES), choices=MESHES)
    parser.add_argument("--patches", type=int, default=None,
                        help="patch count (default: 2500, the built-in scenes their own)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="vpsim-scene-bench-"))
    if args.one:
        print(json.dumps(run_one(args.one, work, args.patches)))
        return 0
    rows = []
    for name in args.meshes:
        command = [sys.executable, __file__, "--one", name, "--work", str(work)]
        if args.patches:
            command += ["--patches", str(args.patches)]
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(f"{'mesh':12s} {'faces':>7s} {'hidden':>13s} {'path':6s} {'patches':>11s} "
          f"{'CV':>5s} {'angle':>5s} {'sliv%':>5s} {'dist med/p90/max (edges)':>24s} "
          f"{'hidden s':>8s} {'patch s':>7s} {'total s':>7s} {'MB':>6s}")
    for r in rows:
        d, edge, t = r["distance_m"], r["edge_m"], r["timings_s"]
        print(f"{r['mesh']:12s} {r['faces']:7d} {r['hidden_faces']:6d} "
              f"({100 * r['hidden_area_share']:3.0f}%) {r['path']:6s} "
              f"{r['patches']:5d}/{r['requested']:<5d} {r['area_cv']:5.2f} "
              f"{r['mean_min_angle_deg']:5.1f} {100 * r['sliver_share']:5.2f} "
              f"{d['median'] / edge:8.2f}/{d['p90'] / edge:.2f}/{d['max'] / edge:.2f}      "
              f"{t['hidden']:8.1f} {t['remesh']:7.1f} {r['wall_s']:7.1f} "
              f"{r['peak_mb']:6.0f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Plan-stage time on third-party-like meshes, built in code: every method, a fresh process.

Each mesh is written to the work folder, then ``vpsim plan MESH -o DIR --height 1.6
--patches N --method M`` (statue settings) runs for each method on the same folder (the scene
stage runs once, with the first method). The table gives the plan stage's split (candidates,
visibility, cover) from plan.json, the whole command's wall time and the process's peak
memory (of the scene stage too, where it ran).

    python scripts/bench_plan_meshes.py [--work DIR] [--meshes torus-knot blob ...]
                                        [--methods sampling offset sphere] [--json FILE]

Meshes (scaled to 1.6 m by ``--height``): ``torus-knot`` (a (2, 3) knot tube, 9.6k faces),
``blob`` (a noisy sphere, 20k faces), ``gear`` (an upright spur gear with a bore, from
manifold3d), ``soup`` (the blob with every face's vertices apart, as a textured mesh's UV
seams leave it: not watertight to the planner), ``parts`` (a figure of 12 overlapping closed
pieces, as a convex decomposition leaves it), ``site`` (a 100 m site of 400 boxes and 300
loose panels, planned in metres with Table I's settings: gamma 1, FOD 1-100 m, 90 deg, 20 mm)
and ``sphere-500k`` (a noisy 500k-face sphere planned at 10,000 patches; not in the default
set).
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

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import ROOT  # noqa: E402

log = logging.getLogger("bench_plan_meshes")

METHODS = ("sampling", "offset", "sphere")


def torus_knot(p: int = 2, q: int = 3, segments: int = 240, sides: int = 20,
               tube: float = 0.35) -> trimesh.Trimesh:
    """A closed tube of radius ``tube`` around the (p, q) torus knot (radii 2 and 1)."""
    t = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    r = 2.0 + np.cos(q * t)
    curve = np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], axis=1)
    tangent = np.roll(curve, -1, axis=0) - np.roll(curve, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    bend = np.roll(tangent, -1, axis=0) - np.roll(tangent, 1, axis=0)
    binormal = np.cross(tangent, bend)
    binormal /= np.linalg.norm(binormal, axis=1, keepdims=True)
    normal = np.cross(binormal, tangent)
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = np.cos(a)[None, :, None] * normal[:, None] + np.sin(a)[None, :, None] * binormal[:, None]
    vertices = (curve[:, None] + tube * ring).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(segments), np.arange(sides), indexing="ij")
    v00 = i * sides + j
    v10 = ((i + 1) % segments) * sides + j
    v01 = i * sides + (j + 1) % sides
    v11 = ((i + 1) % segments) * sides + (j + 1) % sides
    faces = np.concatenate([np.stack([v00, v10, v11], -1).reshape(-1, 3),
                            np.stack([v00, v11, v01], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(vertices, faces)
    mesh.fix_normals()
    return mesh


def _noisy_sphere(mesh: trimesh.Trimesh, amplitude: float = 0.25, seed: int = 0
                  ) -> trimesh.Trimesh:
    """``mesh`` (a unit sphere) displaced along its radius by a few random smooth waves."""
    rng = np.random.default_rng(seed)
    unit = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    radius = np.ones(len(unit))
    for k in range(1, 7):
        axis = rng.normal(size=3)
        radius += amplitude / k * np.sin(2.0 * k * unit @ (axis / np.linalg.norm(axis))
                                         + rng.uniform(0, 2 * np.pi))
    return trimesh.Trimesh(unit * radius[:, None], mesh.faces)


def blob() -> trimesh.Trimesh:
    """A noisy sphere of 20,480 faces."""
    return _noisy_sphere(trimesh.creation.icosphere(subdivisions=4).subdivide())


def gear(teeth: int = 18) -> trimesh.Trimesh:
    """An upright spur gear (axis horizontal) with a bore, from manifold3d."""
    import manifold3d

    angle = np.linspace(0.0, 2.0 * np.pi, 4 * teeth, endpoint=False)
    radius = np.tile([1.0, 1.0, 0.82, 0.82], teeth)
    outline = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    body = manifold3d.Manifold.extrude(manifold3d.CrossSection([outline]), 0.35)
    bore = manifold3d.Manifold.cylinder(0.6, 0.25, 0.25, 64).translate([0.0, 0.0, -0.1])
    out = (body - bore).to_mesh()
    mesh = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    return mesh


def soup() -> trimesh.Trimesh:
    """The blob with every face's three vertices its own: closed in space, open in topology."""
    mesh = blob()
    return trimesh.Trimesh(mesh.triangles.reshape(-1, 3),
                           np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)


def parts() -> trimesh.Trimesh:
    """A standing figure of 12 overlapping closed pieces (not united)."""
    pieces = [trimesh.creation.box((0.9, 0.6, 0.25)),  # base
              trimesh.creation.box((0.45, 0.3, 0.6)),  # hips
              trimesh.creation.box((0.55, 0.32, 0.7)),  # torso
              trimesh.creation.icosphere(3, radius=0.22),  # head
              *(trimesh.creation.capsule(0.65, 0.09) for _ in range(4)),  # limbs
              *(trimesh.creation.icosphere(2, radius=0.12) for _ in range(4))]  # joints
    offsets = [(0, 0, 0.125), (0, 0, 0.85), (0, 0, 1.4), (0, 0, 1.95),
               (-0.13, 0, 0.55), (0.13, 0, 0.55), (-0.38, 0, 1.35), (0.38, 0, 1.35),
               (-0.13, 0, 1.15), (0.13, 0, 1.15), (-0.38, 0, 1.7), (0.38, 0, 1.7)]
    for piece, offset in zip(pieces, offsets, strict=True):
        piece.apply_translation(offset)
    return trimesh.util.concatenate(pieces)


def site(boxes: int = 400, panels: int = 300, size: float = 100.0) -> trimesh.Trimesh:
    """A site of disconnected parts: boxes of 2-10 m (overlapping where they fall so) and
    upright single-triangle panels, on a ``size`` m square."""
    rng = np.random.default_rng(1)
    parts = []
    for _ in range(boxes):
        corner = np.append(rng.uniform(0.0, size - 10.0, 2), 0.0)
        parts.append(trimesh.creation.box(
            bounds=[corner, corner + rng.uniform([2.0, 2.0, 2.0], [10.0, 10.0, 15.0])]))
    for _ in range(panels):
        base = np.append(rng.uniform(0.0, size, 2), 0.0)
        along = np.append(rng.normal(size=2), 0.0)
        along *= rng.uniform(1.0, 4.0) / np.linalg.norm(along)
        triangle = np.array([base, base + along, base + along / 2 + [0.0, 0.0, 3.0]])
        parts.append(trimesh.Trimesh(triangle, [[0, 1, 2]], process=False))
    return trimesh.util.concatenate(parts)


def sphere_500k() -> trimesh.Trimesh:
    """A noisy sphere of about 500k faces."""
    return _noisy_sphere(trimesh.creation.uv_sphere(count=[354, 354]))


STATUE = ("--height", "1.6")
TABLE_I = ("--scale", "1", "--gamma", "1", "--fod", "1,100", "--max-incidence", "90",
           "--focal-35mm", "20")
MESHES: dict[str, tuple[Callable[[], trimesh.Trimesh], int, tuple[str, ...]]] = {
    "torus-knot": (torus_knot, 2500, STATUE), "blob": (blob, 2500, STATUE),
    "gear": (gear, 2500, STATUE), "soup": (soup, 2500, STATUE),
    "parts": (parts, 2500, STATUE), "site": (site, 2500, TABLE_I),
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

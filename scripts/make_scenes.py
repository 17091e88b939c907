#!/usr/bin/env python3
"""Generate vpsim's built-in scene meshes: ``statue.ply`` and ``tower.ply``.

Both meshes are built from primitives with manifold3d booleans, so each is a single watertight,
consistently wound solid with outward normals. They are written in the world frame of vpsim
(metres, Z up, resting on z = 0, bounding box centred in x and y) as binary little-endian PLY.

* statue -- a cloaked figure on a pedestal, 1.12 x 1.37 x 1.68 m (like the paper's Target 2):
  legs with a gap between them, a solid folded skirt whose hem overhangs them, one arm
  outstretched with a torch, one arm akimbo (a wide-open loop between arm and torso), a folded
  cape hanging from the shoulders and lying on the back (solid, no gap behind it) whose flared
  hem overhangs the skirt, a head wider than the neck, and a pedestal with two niches and an
  overhanging cornice.
* tower -- a high-rise, 85 x 100 x 180 m (like the paper's Target 1): a podium with a street
  colonnade and a sunken courtyard, an L-shaped lower tier (deep re-entrant corner) with loggia
  bands, set-back upper tiers, a cantilevered sky block overhanging the lower tiers, and a roof
  with plant room, tanks and a spire.

The script is deterministic (no randomness): running it twice writes byte-identical files.
It deliberately does not import vpsim.

Usage: python scripts/make_scenes.py [--out scenes/]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import manifold3d as mf
import numpy as np

Manifold = mf.Manifold

STATUE_SIZE = (1.12, 1.37, 1.68)
TOWER_SIZE = (85.0, 100.0, 180.0)


# --------------------------------------------------------------------------------------------
# primitives
# --------------------------------------------------------------------------------------------


def box(lo: Sequence[float], hi: Sequence[float]) -> Manifold:
    """Axis-aligned box with corners ``lo`` and ``hi``."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    return Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def ellipsoid(center: Sequence[float], radii: Sequence[float], seg: int = 32) -> Manifold:
    return Manifold.sphere(1.0, seg).scale(tuple(radii)).translate(tuple(center))


def sphere(center: Sequence[float], r: float, seg: int = 24) -> Manifold:
    return Manifold.sphere(r, seg).translate(tuple(center))


def limb(points: Sequence[Sequence[float]], radii: Sequence[float], seg: int = 24) -> Manifold:
    """Chain of tapered capsules (convex hulls of consecutive spheres)."""
    balls = [sphere(p, r, seg) for p, r in zip(points, radii, strict=True)]
    parts = [Manifold.batch_hull([a, b]) for a, b in zip(balls[:-1], balls[1:], strict=True)]
    return Manifold.batch_boolean(parts, mf.OpType.Add)


def zcyl(center_xy: Sequence[float], z0: float, z1: float, r0: float, r1: float | None = None,
         seg: int = 48) -> Manifold:
    """Vertical cylinder / frustum from z0 to z1."""
    r1 = r0 if r1 is None else r1
    return Manifold.cylinder(z1 - z0, r0, r1, seg).translate((center_xy[0], center_xy[1], z0))


def revolved_solid(z_top: float, z_bot: float, r_top: float, r_bot: float, n_prof: int, seg: int,
                   flare: float = 1.0) -> Manifold:
    """Closed, filled surface of revolution about the z axis (a bell), r growing downwards.

    Flat top and bottom; the bottom (hem underside) faces straight down.
    """
    t = np.linspace(0.0, 1.0, n_prof)
    r_out = r_top + (r_bot - r_top) * t**flare
    z = z_top + (z_bot - z_top) * t
    # side profile from the top rim down to the hem, then in along the underside to the axis
    # (intermediate points keep the underside's triangles small under the fold warp)
    under = np.linspace(r_bot, 0.0, 5)[1:]
    poly = np.vstack([[[0.0, z_top]], np.column_stack([r_out, z]),
                      np.column_stack([under, np.full_like(under, z_bot)])])
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if area < 0:
        poly = poly[::-1]
    return Manifold.revolve(mf.CrossSection([poly]), seg)


def fold_warp(z_top: float, z_bot: float, amp: float, k: int, sx: float = 1.0):
    """Radial sinusoidal folds whose amplitude grows from z_top to z_bot; then scale x by sx."""

    def warp(v: np.ndarray) -> np.ndarray:
        v = np.array(v, dtype=float)
        theta = np.arctan2(v[:, 1], v[:, 0])
        t = np.clip((z_top - v[:, 2]) / (z_top - z_bot), 0.0, 1.0)
        s = 1.0 + amp * t * np.sin(k * theta)
        v[:, 0] *= s * sx
        v[:, 1] *= s
        return v

    return warp


# --------------------------------------------------------------------------------------------
# statue
# --------------------------------------------------------------------------------------------


def build_statue() -> Manifold:
    parts: list[Manifold] = []

    # ---- pedestal: plinth, shaft with an arched niche in front (-x), overhanging cornice
    plinth = box((-0.50, -0.50, 0.00), (0.50, 0.50, 0.08))
    shaft = box((-0.40, -0.40, 0.08), (0.40, 0.40, 0.405))
    cornice = box((-0.46, -0.46, 0.40), (0.46, 0.46, 0.46))
    niche = box((-0.45, -0.12, 0.14), (-0.24, 0.12, 0.26))
    arch = Manifold.cylinder(0.21, 0.12, 0.12, 48).rotate((0.0, 90.0, 0.0))
    niche = niche + arch.translate((-0.45, 0.0, 0.26))
    # a second, shallower niche on the right flank (+y)
    niche2 = box((-0.10, 0.30, 0.14), (0.10, 0.45, 0.24))
    arch2 = Manifold.cylinder(0.15, 0.10, 0.10, 48).rotate((-90.0, 0.0, 0.0))
    niche2 = niche2 + arch2.translate((0.0, 0.30, 0.24))
    pedestal = plinth + shaft + cornice - niche - niche2
    parts.append(pedestal)

    # ---- round figure plinth on the cornice
    z1 = 0.50
    parts.append(zcyl((0.0, 0.0), 0.455, z1, 0.30, 0.28, 64))

    # ---- feet and legs (spread stance: a gap between the legs)
    for s in (-1.0, 1.0):
        parts.append(ellipsoid((-0.05, s * 0.15, z1 + 0.02), (0.12, 0.055, 0.045), 24))
        parts.append(limb(
            [(0.0, s * 0.15, z1 + 0.06), (-0.015, s * 0.12, z1 + 0.30),
             (0.0, s * 0.085, z1 + 0.56)],
            [0.045, 0.058, 0.078], 24))

    # ---- pelvis, torso, shoulders, neck, head (head wider than neck)
    parts.append(ellipsoid((0.0, 0.0, z1 + 0.585), (0.12, 0.17, 0.10), 32))
    torso = Manifold.batch_hull([
        ellipsoid((0.0, 0.0, z1 + 0.66), (0.11, 0.15, 0.08), 32),
        ellipsoid((-0.01, 0.0, z1 + 0.85), (0.13, 0.20, 0.11), 32),
        sphere((0.0, 0.19, z1 + 0.92), 0.065, 24),
        sphere((0.0, -0.19, z1 + 0.92), 0.065, 24),
    ])
    parts.append(torso)
    parts.append(zcyl((0.0, 0.0), z1 + 0.90, z1 + 1.03, 0.048, 0.044, 32))
    parts.append(ellipsoid((-0.005, 0.0, z1 + 1.09), (0.095, 0.082, 0.11), 32))
    parts.append(ellipsoid((-0.085, 0.0, z1 + 1.075), (0.025, 0.018, 0.03), 16))  # nose
    parts.append(ellipsoid((0.025, 0.0, z1 + 1.125), (0.085, 0.09, 0.085), 32))  # hair / cap

    # ---- right arm outstretched (+y), slightly raised and forward, holding a short torch
    parts.append(limb(
        [(0.0, 0.20, z1 + 0.91), (-0.05, 0.44, z1 + 0.97), (-0.12, 0.64, z1 + 1.03)],
        [0.055, 0.043, 0.034], 24))
    parts.append(ellipsoid((-0.135, 0.685, z1 + 1.045), (0.05, 0.045, 0.04), 24))
    parts.append(zcyl((-0.14, 0.69), z1 + 0.98, z1 + 1.16, 0.018, 0.022, 24))
    parts.append(zcyl((-0.14, 0.69), z1 + 1.16, z1 + 1.20, 0.022, 0.045, 32))

    # ---- left arm akimbo: hand on the hip, the elbow well out, so that the loop between arm
    # and torso is a wide opening (about 0.25 m across) rather than a slot
    parts.append(limb(
        [(0.0, -0.20, z1 + 0.91), (0.02, -0.48, z1 + 0.77), (0.0, -0.19, z1 + 0.62)],
        [0.055, 0.045, 0.038], 24))

    # ---- solid skirt (a filled bell, radial folds on the outside); its flat hem overhangs the
    # legs, which emerge below it with the gap between them
    skirt = revolved_solid(z1 + 0.64, z1 + 0.34, 0.150, 0.235, 16, 72, flare=1.2)
    skirt = skirt.warp_batch(fold_warp(z1 + 0.64, z1 + 0.34, 0.03, 11, sx=0.78))
    parts.append(skirt)
    # belt at the waist, over the top of the skirt
    parts.append(zcyl((0.0, 0.0), z1 + 0.60, z1 + 0.67, 0.155, 0.15, 72).scale((0.78, 1.0, 1.0)))

    # ---- cape hanging from the shoulders and lying on the back: a solid half-bell behind the
    # figure (+x), merged with the torso (no gap behind it), folded, flaring out towards its
    # hem, which overhangs the back of the skirt
    cape = revolved_solid(z1 + 0.95, z1 + 0.345, 0.17, 0.32, 20, 72, flare=2.0)
    cape = cape.warp_batch(fold_warp(z1 + 0.95, z1 + 0.345, 0.05, 9, sx=0.75))
    cape = cape.trim_by_plane((1.0, 0.0, 0.0), 0.0)
    parts.append(cape)

    return Manifold.batch_boolean(parts, mf.OpType.Add)


# --------------------------------------------------------------------------------------------
# tower
# --------------------------------------------------------------------------------------------


def build_tower() -> Manifold:
    mass: list[Manifold] = []  # building volumes
    cut: list[Manifold] = []  # recesses carved out of them
    detail: list[Manifold] = []  # columns, fins, balconies, roof plant (added after the cuts)

    # ---- podium (80 x 100 x 22 m) with a street colonnade on the south face and a courtyard
    mass.append(box((-40.0, -50.0, 0.0), (40.0, 50.0, 22.0)))
    cut.append(box((-34.0, -51.0, -1.0), (34.0, -43.0, 8.0)))  # colonnade, 7 m deep
    cut.append(box((12.0, 14.0, 12.0), (34.0, 42.0, 23.0)))  # sunken courtyard in the roof
    cut.append(box((-34.0, 43.0, -1.0), (-10.0, 51.0, 6.0)))  # north loading bay
    for x in np.linspace(-30.0, 30.0, 9):
        detail.append(zcyl((float(x), -46.5), 0.0, 8.5, 0.9, 0.9, 48))

    # ---- tier 1: L-shaped (deep re-entrant corner), with loggia bands on two facades
    mass.append(box((-30.0, -36.0, 21.0), (30.0, 36.0, 86.0)))
    cut.append(box((8.0, 10.0, 22.0), (31.0, 37.0, 87.0)))  # re-entrant corner, 22 x 26 m
    for z in (30.0, 42.0, 54.0, 66.0):
        cut.append(box((-31.0, -28.0, z), (-26.0, 28.0, z + 4.0)))  # west loggias, 4 m deep
        cut.append(box((-24.0, -37.0, z + 6.0), (4.0, -33.0, z + 9.0)))  # south loggias
    for y in np.arange(13.0, 34.1, 3.0):  # fins on the two faces of the re-entrant corner
        detail.append(box((7.5, float(y) - 0.25, 23.0), (9.2, float(y) + 0.25, 85.0)))
    for x in np.arange(12.0, 28.1, 3.0):
        detail.append(box((float(x) - 0.25, 9.5, 23.0), (float(x) + 0.25, 11.2, 85.0)))
    for z in (40.0, 56.0, 72.0):  # balconies projecting into the re-entrant corner
        detail.append(box((7.0, 8.0, z), (12.0, 24.0, z + 0.8)))

    # ---- tier 2: set back, with a full-height slot on the east face and fins on two faces
    mass.append(box((-22.0, -26.0, 85.0), (22.0, 26.0, 131.0)))
    cut.append(box((18.0, -6.0, 86.0), (23.0, 6.0, 131.5)))
    for x in np.arange(-20.0, 20.1, 4.0):
        detail.append(box((float(x) - 0.3, 25.5, 86.0), (float(x) + 0.3, 27.2, 130.0)))
    for y in np.arange(-24.0, 24.1, 4.0):
        detail.append(box((-23.2, float(y) - 0.3, 86.0), (-21.5, float(y) + 0.3, 130.0)))

    # ---- cantilevered sky block (85 m wide): projects 20 m beyond tier 2 on both sides (x) and
    # 6 m beyond its south face, over the lower tiers
    mass.append(box((-42.5, -32.0, 130.0), (42.5, 4.0, 146.0)))
    cut.append(box((-30.0, -33.0, 134.0), (30.0, -27.0, 142.0)))  # sky-garden loggia (south)
    for x in (-40.0, -31.0, 27.0, 36.0):  # downstand beams under the cantilever
        detail.append(box((x, -32.0, 127.0), (x + 1.5, 4.0, 130.5)))
    for x in np.arange(-40.0, 40.1, 5.0):  # mullions on its north face
        detail.append(box((float(x) - 0.3, 3.5, 130.5), (float(x) + 0.3, 4.8, 145.5)))

    # ---- tier 3 (notched corner, fins) and roof: plant room, tanks, spire
    mass.append(box((-15.0, -16.0, 145.0), (15.0, 16.0, 164.0)))
    cut.append(box((-16.0, -17.0, 150.0), (-9.0, -10.0, 165.0)))
    for x in np.arange(-13.0, 13.1, 2.6):
        detail.append(box((float(x) - 0.25, 15.5, 146.0), (float(x) + 0.25, 16.9, 163.0)))
        if x > -8.0:
            detail.append(box((float(x) - 0.25, -16.9, 146.0), (float(x) + 0.25, -15.5, 163.0)))
    detail.append(box((-8.0, -6.0, 163.5), (8.0, 8.0, 170.0)))  # plant room
    detail.append(zcyl((10.5, 10.5), 163.5, 168.0, 2.6, 2.6, 48))  # water tanks
    detail.append(zcyl((10.5, -10.0), 163.5, 167.0, 2.2, 2.2, 48))
    detail.append(zcyl((0.0, 1.0), 169.5, 172.0, 3.0, 2.4, 48))  # spire base
    detail.append(zcyl((0.0, 1.0), 171.5, 180.0, 1.2, 0.25, 48))  # spire

    union = mf.OpType.Add
    body = Manifold.batch_boolean(mass, union) - Manifold.batch_boolean(cut, union)
    return body + Manifold.batch_boolean(detail, union)


# --------------------------------------------------------------------------------------------
# normalisation and output
# --------------------------------------------------------------------------------------------


def to_arrays(m: Manifold, size: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (scaled per axis to ``size``, min z = 0, bbox centred in x, y) and faces."""
    if m.status() != mf.Error.NoError:
        raise RuntimeError(f"manifold error: {m.status()}")
    parts = sorted(m.decompose(), key=lambda p: -p.volume())
    if len(parts) > 1:
        # booleans of nearly tangent curved surfaces can leave slivers of ~zero volume: drop
        # them, but refuse to drop anything real
        if sum(abs(p.volume()) for p in parts[1:]) > 1e-6 * parts[0].volume():
            raise RuntimeError(f"mesh has {len(parts)} disconnected parts")
        m = parts[0]
    mesh = m.to_mesh64()
    v = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    f = np.asarray(mesh.tri_verts, dtype=np.int64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = np.asarray(size, dtype=np.float64)
    v = (v - lo) / (hi - lo) * size
    v[:, 0] -= size[0] / 2.0
    v[:, 1] -= size[1] / 2.0
    return v, f


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    header = (
        "ply\n"
        "format binary_little_endian 1.0\n"
        "comment vpsim built-in scene, metres, Z up\n"
        f"element vertex {len(v)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).encode("ascii")
    faces = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(np.ascontiguousarray(v, dtype="<f8").tobytes())
        fh.write(faces.tobytes())
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "scenes")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, build, size in (("statue", build_statue, STATUE_SIZE),
                              ("tower", build_tower, TOWER_SIZE)):
        v, f = to_arrays(build(), size)
        write_ply(args.out / f"{name}.ply", v, f)
        print(f"{name}: {len(f)} faces, {len(v)} vertices, bbox {np.ptp(v, axis=0).round(4)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

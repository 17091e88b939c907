"""Meshes unlike the built-in scenes, built in code (nothing large is committed): part soups, an
overlapping pair of closed boxes, a sealed cavity, parts of wildly different face sizes, a huge
subdivided sphere, a textured OBJ with its .mtl and PNG, a torus knot, a noisy blob, a gear, a
mesh split at every seam, and figures of overlapping closed pieces.

Each builder returns a trimesh.Trimesh in metres, Z up, resting on z = 0 unless it says otherwise,
and is deterministic for its seed. Used by the tests and by scripts/bench_scene_meshes.py and
scripts/bench_plan_meshes.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image


def grid_box(lo: tuple[float, float, float], hi: tuple[float, float, float], step: float
             ) -> trimesh.Trimesh:
    """Closed axis-aligned box from ``lo`` to ``hi`` (m), each side split into a grid of squares
    of about ``step`` (m) per side, two triangles each, with the grid lines at lo + k * step."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    counts = np.maximum(1, np.round((hi_a - lo_a) / step).astype(int))
    axes = [np.linspace(lo_a[d], hi_a[d], counts[d] + 1) for d in range(3)]
    vertices, faces = [], []
    for d in range(3):
        u, v = [k for k in range(3) if k != d]
        for side, value in ((0, lo_a[d]), (1, hi_a[d])):
            gu, gv = np.meshgrid(axes[u], axes[v], indexing="ij")
            p = np.zeros(gu.shape + (3,))
            p[..., u], p[..., v], p[..., d] = gu, gv, value
            base = sum(len(x) for x in vertices)
            nu, nv = gu.shape
            idx = base + np.arange(nu * nv).reshape(nu, nv)
            a, b, c, e = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            quads = np.stack([a, b, c, e], axis=-1).reshape(-1, 4)
            tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
            # outward: the normal of (u, v) order is +d for a cyclic (u, v, d), so flip as needed
            cyclic = (u, v, d) in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
            if cyclic != bool(side):
                tri = tri[:, ::-1]
            vertices.append(p.reshape(-1, 3))
            faces.append(tri)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    mesh.merge_vertices()
    return mesh


def overlapping_boxes() -> tuple[trimesh.Trimesh, int]:
    """Two closed boxes that overlap (a 2 m cube and a 2 x 3 x 2.5 m box through it), gridded
    at 0.5 m so that no face straddles the other box's surface. Returns the mesh and the exact
    number of faces (ground-contact faces excluded) that lie inside the other box."""
    boxes = [((0.0, 0.0, 0.0), (2.0, 2.0, 2.0)), ((1.0, -0.5, 0.0), (3.0, 2.5, 2.5))]
    parts = [grid_box(lo, hi, 0.5) for lo, hi in boxes]
    inside = 0
    for k, part in enumerate(parts):
        lo, hi = (np.asarray(x) for x in boxes[1 - k])
        c = part.triangles_center
        on_ground = (part.face_normals[:, 2] < -0.9) & (c[:, 2] < 1e-9)
        strictly = np.all((c > lo + 1e-9) & (c < hi - 1e-9), axis=1)
        # a face on the other box's bottom plane (z = 0) inside its footprint is enclosed too
        floor = (np.abs(c[:, 2]) < 1e-9) & np.all((c[:, :2] > lo[:2]) & (c[:, :2] < hi[:2]), axis=1)
        inside += int(np.count_nonzero((strictly | floor) & ~on_ground))
    return trimesh.util.concatenate(parts), inside


def cavity_box() -> tuple[trimesh.Trimesh, int]:
    """A closed 3 m box with a sealed 1 m cubic cavity inside (its faces point into the cavity).
    Returns the mesh and the number of cavity faces."""
    outer = grid_box((0.0, 0.0, 0.0), (3.0, 3.0, 3.0), 0.5)
    inner = grid_box((1.0, 1.0, 1.0), (2.0, 2.0, 2.0), 0.5)
    inner.invert()
    return trimesh.util.concatenate([outer, inner]), len(inner.faces)


def site_soup(n_boxes: int = 1200, n_triangles: int = 800, size: float = 100.0, seed: int = 0
              ) -> trimesh.Trimesh:
    """A part soup on a ``size`` m site: closed boxes of 1-8 m (overlapping where they fall so),
    and loose single triangles (free-standing panels and ground pieces), all disconnected."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(n_boxes):
        extent = rng.uniform([1.0, 1.0, 1.0], [8.0, 8.0, 12.0])
        corner = np.append(rng.uniform(0.0, size - 8.0, 2), 0.0)
        parts.append(trimesh.creation.box(bounds=[corner, corner + extent]))
    for _ in range(n_triangles):
        centre = np.append(rng.uniform(0.0, size, 2), 0.0)
        edge = rng.uniform(0.5, 4.0)
        if rng.random() < 0.5:  # an upright panel
            a = rng.uniform(0, 2 * np.pi)
            along = np.array([np.cos(a), np.sin(a), 0.0]) * edge
            tri = np.array([centre, centre + along, centre + along / 2 + [0, 0, edge]])
        else:  # a ground piece lying just above the ground
            tri = centre + np.append(rng.uniform(-edge, edge, (3, 2)), np.full((3, 1), 0.05), 1)
        parts.append(trimesh.Trimesh(tri, [[0, 1, 2]], process=False))
    return trimesh.util.concatenate(parts)


def multi_scale_parts() -> trimesh.Trimesh:
    """A coarse 10 m block (12 faces, ~8 m edges) beside a finely tessellated 1 m sphere
    (faces ~1,000 times smaller) and a medium cylinder, disconnected."""
    block = trimesh.creation.box(bounds=[[0.0, 0.0, 0.0], [10.0, 6.0, 4.0]])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    sphere.apply_translation([13.0, 3.0, 1.0])
    cylinder = trimesh.creation.cylinder(radius=0.8, height=6.0, sections=48)
    cylinder.apply_translation([5.0, 9.0, 3.0])
    return trimesh.util.concatenate([block, sphere, cylinder])


def subdivided_sphere(faces: int = 300_000) -> trimesh.Trimesh:
    """A unit-radius sphere of about ``faces`` faces (icosphere, then split), resting on z = 0."""
    subdivisions = int(np.ceil(np.log(faces / 20) / np.log(4)))
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    sphere.apply_translation([0.0, 0.0, 1.0])
    return sphere


def write_textured_obj(folder: Path, size: int = 256, seed: int = 0) -> Path:
    """A 1 m cube-like box with UVs into a red/blue checker PNG, as box.obj + box.mtl +
    checker.png in ``folder``; returns the OBJ's path."""
    folder.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    mesh = mesh.subdivide().subdivide()
    mesh.apply_translation([0.0, 0.0, 0.5])
    v = np.asarray(mesh.vertices)
    uv = np.stack([(v[:, 0] + v[:, 1]) / 2 % 1.0, v[:, 2]], axis=1)
    yy, xx = np.mgrid[0:size, 0:size]
    cells = ((xx // (size // 8)) + (yy // (size // 8))) % 2
    image = np.zeros((size, size, 3), np.uint8)
    image[cells == 0] = (220, 30, 30)
    image[cells == 1] = (30, 30, 220)
    rng = np.random.default_rng(seed)
    image = np.clip(image.astype(int) + rng.integers(-20, 20, image.shape), 0, 255).astype(np.uint8)
    Image.fromarray(image).save(folder / "checker.png")
    (folder / "box.mtl").write_text("newmtl checker\nKd 1 1 1\nmap_Kd checker.png\n")
    lines = ["mtllib box.mtl"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
    lines.append("usemtl checker")
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in np.asarray(mesh.faces) + 1]
    path = folder / "box.obj"
    path.write_text("\n".join(lines) + "\n")
    return path


def convex_pieces_figure(n_pieces: int = 80, height: float = 1.6, seed: int = 0
                         ) -> trimesh.Trimesh:
    """A figure ``height`` m tall as a convex decomposition would give it: ``n_pieces`` closed
    convex hulls of clusters of points inside a body of ellipsoids (torso, head, arms, legs),
    each grown by 15 % about its centre so that neighbours overlap."""
    from scipy.cluster.vq import kmeans2

    rng = np.random.default_rng(seed)
    # (centre, semi-axes) in units of the height
    body = [((0.0, 0.0, 0.62), (0.16, 0.10, 0.20)), ((0.0, 0.0, 0.90), (0.09, 0.09, 0.10)),
            ((-0.24, 0.0, 0.66), (0.16, 0.05, 0.05)), ((0.24, 0.0, 0.66), (0.16, 0.05, 0.05)),
            ((-0.07, 0.0, 0.22), (0.06, 0.06, 0.22)), ((0.07, 0.0, 0.22), (0.06, 0.06, 0.22))]
    points = []
    for centre, axes in body:
        p = rng.normal(size=(4000, 3))
        p *= (rng.random((4000, 1)) ** (1 / 3)) / np.linalg.norm(p, axis=1, keepdims=True)
        points.append(np.asarray(centre) + p * np.asarray(axes))
    points = np.concatenate(points) * height
    _, labels = kmeans2(points, n_pieces, seed=seed, minit="++")
    parts = []
    for k in range(n_pieces):
        cluster = points[labels == k]
        if len(cluster) < 8:
            continue
        hull = trimesh.convex.convex_hull(cluster)
        centre = hull.centroid
        hull.apply_translation(-centre)
        hull.apply_scale(1.15)
        hull.apply_translation(centre)
        parts.append(hull)
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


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


def seam_soup() -> trimesh.Trimesh:
    """The blob with every face's three vertices its own: closed in space, open in topology."""
    mesh = blob()
    return trimesh.Trimesh(mesh.triangles.reshape(-1, 3),
                           np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)


def overlapping_pieces() -> trimesh.Trimesh:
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


def sphere_500k() -> trimesh.Trimesh:
    """A noisy sphere of about 500k faces."""
    return _noisy_sphere(trimesh.creation.uv_sphere(count=[354, 354]))

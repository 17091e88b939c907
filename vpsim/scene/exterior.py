"""The visible outer surface of a target: which faces a camera outside it can ever see, and a
closed proxy of that surface for meshes that are not a clean surface (part soups, open shells,
overlapping or intersecting parts).

Pure functions over numpy arrays and trimesh meshes (world frame: metres, Z up, ground z = 0).

Hidden faces (:func:`hidden_faces`): a face is *visible* when a ray from one of its sample points
(the centroid and three interior points) escapes: it hits no face of the target and either climbs
(d_z >= 0) or comes down on the ground outside the target's footprint (its x-y bounding box), where
it has crossed open space a camera can reach. The ground z = 0 is opaque: a point below it sees
nothing. Rays go out on both sides of the face (a thin wall is seen from either side), in
``n_directions`` directions spread over the sphere (a Fibonacci sphere turned at random per sample
point, seeded). A face none of whose rays escapes lies inside another closed part or in a sealed
enclosure, and cannot be a patch.

Proxy (:func:`outer_proxy`): the boundary of the region no camera can enter, at the patch scale. On
a grid of spacing h (a quarter of the patch edge), the unsigned distance d to the surface
(nearest of dense surface samples), the *exterior* is the set of grid points with d > h connected
to the top or sides of the grid; marching cubes on (d - h) over the exterior, negative elsewhere,
gives a closed surface offset by h outward from the visible surface: gaps narrower than 2 h close,
thin walls become slabs of thickness 2 h, everything enclosed is filled. It is closed on the ground
by a cap at z ~ 0, which :mod:`vpsim.scene.patches` drops after remeshing (as it drops the ground
faces of any target): remeshing a closed surface leaves no boundary to crowd small triangles
against.

Ground contact (:func:`ground_faces`): faces that face down and lie on z = 0 rest on the ground;
no camera sees them, and they are not part of the surface to cover.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from vpsim.core.raycast import RayCaster

log = logging.getLogger(__name__)

#: sample points of a face, as barycentric coordinates: three interior points and the centroid
_SAMPLE_BARY = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3],
                         [1 / 3, 1 / 3, 1 / 3]])
#: ray directions per sample point (each cast to both sides; each sample point turns them its
#: own way, so a face tries at least 4 x 2 x 64 different directions)
N_DIRECTIONS = 64
#: most sample points on one face
MAX_SAMPLES = 64
#: a face smaller than (TINY x the sample spacing) squared is judged by its centroid alone
TINY = 0.05
#: after this many directions, when more than SOLID_CHECK_ABOVE sample points have not escaped,
#: those inside closed parts (ray parity along PARITY_DIRECTIONS) need no more rays
SOLID_CHECK_AFTER = 8
SOLID_CHECK_ABOVE = 1000
PARITY_DIRECTIONS = np.array([[0.123, 0.231, 0.965], [-0.412, 0.087, 0.907]])
PARITY_DIRECTIONS /= np.linalg.norm(PARITY_DIRECTIONS, axis=1, keepdims=True)
MAX_CROSSINGS = 64
#: ray origins start this fraction of the bounding diagonal off the face
RAY_OFFSET = 1e-5
#: the proxy grid holds at most this many points (the spacing grows beyond)
MAX_GRID_POINTS = 40_000_000
#: surface samples per h^2 of area (mean spacing ~ h / 3)
SAMPLES_PER_H2 = 9.0


GROUND_NORMAL_Z = -0.9  # faces with n_z below this ...
GROUND_TOLERANCE = 1e-3  # ... and all vertices within this fraction of the diagonal of z = 0

HIDDEN_DEFINITION = (
    "faces no camera outside the target can see: no ray from the face (centroid and three "
    "interior points, more on large faces, 128 directions each) escapes to the open sky or "
    "to the ground outside the target's footprint; or the face lies below the ground")


@dataclass(frozen=True)
class HiddenFaces:
    """Which faces no outside camera can see, and why: hidden (F,) bool; below_ground (F,) bool,
    hidden because every sample point is below z = 0; the rest of the hidden faces are enclosed
    (inside another part, or in a sealed cavity: no ray escapes)."""

    hidden: np.ndarray
    below_ground: np.ndarray

    def summary(self, areas: np.ndarray) -> dict[str, float | int]:
        """Counts and areas (m^2) of the hidden faces by reason; areas (F,) in m^2."""
        out: dict[str, float | int] = {
            "n_faces": int(np.count_nonzero(self.hidden)),
            "area_m2": float(areas[self.hidden].sum()),
        }
        for key, mask in (("enclosed", self.hidden & ~self.below_ground),
                          ("below_ground", self.below_ground)):
            out[f"{key}_faces"] = int(np.count_nonzero(mask))
            out[f"{key}_area_m2"] = float(areas[mask].sum())
        return out


def _fibonacci(count: int) -> np.ndarray:
    """``count`` unit vectors (count, 3) spread evenly over the sphere."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _random_rotations(count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` random rotation matrices (count, 3, 3), from uniform unit quaternions."""
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def hidden_faces(mesh: trimesh.Trimesh, candidates: np.ndarray | None = None,
                 spacing_m: float | None = None, n_directions: int = N_DIRECTIONS,
                 seed: int = 0) -> HiddenFaces:
    """Faces of ``mesh`` (world frame, outward normals) that no camera outside it can see (see
    the module doc).

    ``candidates`` (F,) bool limits the test to those faces (others count as visible); the whole
    mesh always occludes. Every face is sampled at its centroid and three interior points, and a
    face larger than ``spacing_m`` squared at about one more random point per ``spacing_m``
    squared (at most MAX_SAMPLES in all), so a large face partly covered by another part is
    judged by its uncovered part too; a face smaller than (TINY * ``spacing_m``) squared is
    judged by its centroid alone. Sample points still enclosed after SOLID_CHECK_AFTER
    directions that lie inside closed parts (_inside_closed_parts) are settled at once.
    Deterministic for a seed.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    n_faces = len(tri)
    test = np.ones(n_faces, dtype=bool) if candidates is None else np.asarray(candidates, bool)
    flat = tri.reshape(-1, 3)
    bounds = np.array([flat.min(axis=0), flat.max(axis=0)]) if len(flat) else np.zeros((2, 3))
    offset = RAY_OFFSET * max(float(np.linalg.norm(bounds[1] - bounds[0])), 1e-9)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    rng = np.random.default_rng(seed)
    face, points = _sample_points(tri, test, spacing_m, rng)
    below_point = points[:, 2] < -offset
    below = test & ~np.bincount(face[~below_point], minlength=n_faces).astype(bool)
    visible = ~test
    caster = RayCaster(tri)
    sphere = _fibonacci(n_directions)
    lo, hi = bounds[0, :2] - offset, bounds[1, :2] + offset
    # pending sample points: their face, position and turn of the sphere
    keep = ~below_point
    face, points = face[keep], points[keep]
    rotations = _random_rotations(len(face), rng)
    for k in range(n_directions):
        if k == SOLID_CHECK_AFTER and len(face) > SOLID_CHECK_ABOVE:
            # what has not escaped yet lies mostly inside closed parts: settle that at once
            solid = _inside_closed_parts(mesh, normals, face, points, offset)
            face, points, rotations = face[~solid], points[~solid], rotations[~solid]
        for sign in (1.0, -1.0):
            if len(face) == 0:
                break
            direction = sign * (rotations @ sphere[k])  # (P, 3)
            side = np.where(np.einsum("pd,pd->p", direction, normals[face]) < 0, -1.0, 1.0)
            origin = points + (offset * side)[:, None] * normals[face]
            distance, _ = caster.first_hit(origin, direction)
            free = ~np.isfinite(distance)
            down = free & (direction[:, 2] < 0)
            if down.any():
                t = -origin[down, 2] / direction[down, 2]
                ground = origin[down, :2] + t[:, None] * direction[down, :2]
                free[np.flatnonzero(down)[np.all((ground >= lo) & (ground <= hi), axis=1)]] = False
            visible[face[free]] = True
            keep = ~visible[face]
            face, points, rotations = face[keep], points[keep], rotations[keep]
    return HiddenFaces(hidden=~visible | below, below_ground=below)


def _inside_closed_parts(mesh: trimesh.Trimesh, normals: np.ndarray, face: np.ndarray,
                         points: np.ndarray, offset: float) -> np.ndarray:
    """Which sample points (P,) of faces ``face`` (P,) lie inside the closed parts of ``mesh``
    on both sides of their face (normals (F, 3), outward): along each of PARITY_DIRECTIONS the
    signed count of crossings of closed parts' faces (leaving +1, entering -1) from the point,
    moved ``offset`` off the face, is at least one. A point inside a closed solid sees nothing
    outside it; only closed (watertight) parts count, so loose sheets cannot fool the count. A
    ray that crosses more than MAX_CROSSINGS faces leaves its point undecided (False)."""
    labels, closed_part = parts(mesh)
    closed = closed_part[labels]
    inside = np.zeros(len(face), dtype=bool)
    if not closed.any():
        return inside
    caster = RayCaster(np.asarray(mesh.triangles)[closed])
    closed_normals = normals[closed]
    inside[:] = True
    for side in (1.0, -1.0):
        start = points + (side * offset) * normals[face]
        for direction in PARITY_DIRECTIONS:
            todo = np.flatnonzero(inside)
            origin, count = start[todo], np.zeros(len(todo), dtype=np.int64)
            for _ in range(MAX_CROSSINGS):
                if len(todo) == 0:
                    break
                distance, hit = caster.first_hit(origin, np.broadcast_to(direction, origin.shape))
                crossed = np.isfinite(distance)
                out = todo[~crossed]
                inside[out[count[~crossed] < 1]] = False
                todo, origin, count = todo[crossed], origin[crossed], count[crossed]
                hit, distance = hit[crossed], distance[crossed]
                count += np.where(closed_normals[hit] @ direction > 0, 1, -1)
                origin = origin + (distance + offset)[:, None] * direction
            inside[todo] = False
    return inside


def parts(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """The connected parts of ``mesh`` (faces joined by manifold edges): the part of each face
    (F,) int, and whether each part is closed (P,) bool: every edge of it shared by exactly two
    of its faces."""
    faces = np.asarray(mesh.faces)
    n = len(faces)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, n)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, inverse, uses = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    open_edge = uses[inverse.ravel()] != 2  # edge k belongs to face k % F
    n_parts = int(labels.max()) + 1 if n else 0
    is_open = np.bincount(np.tile(labels, 3), weights=open_edge, minlength=n_parts) > 0
    return labels, ~is_open


def _sample_points(tri: np.ndarray, test: np.ndarray, spacing_m: float | None,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sample points of the faces ``test`` (F,) of triangles (F, 3, 3): the face of each (P,)
    and its position (P, 3); see hidden_faces."""
    index = np.flatnonzero(test)
    area = 0.5 * np.linalg.norm(np.cross(tri[index, 1] - tri[index, 0],
                                         tri[index, 2] - tri[index, 0]), axis=1)
    tiny = area < (TINY * spacing_m) ** 2 if spacing_m else np.zeros(len(index), dtype=bool)
    face = np.concatenate([index[tiny], np.repeat(index[~tiny], len(_SAMPLE_BARY))])
    points = np.concatenate([tri[index[tiny]].mean(axis=1), np.einsum(
        "sk,fkd->fsd", _SAMPLE_BARY, tri[index[~tiny]]).reshape(-1, 3)])
    if spacing_m is not None and spacing_m > 0 and len(index):
        extra = np.minimum(np.floor(area / spacing_m**2), MAX_SAMPLES - len(_SAMPLE_BARY))
        more = np.repeat(index, extra.astype(np.int64))
        face = np.concatenate([face, more])
        points = np.concatenate([points, random_points(tri[more], rng)])
    return face, points


# --------------------------------------------------------------------------------------------
# proxy


@dataclass(frozen=True)
class Proxy:
    """A closed proxy of the outer surface: vertices (V, 3) m, faces (F, 3), grid spacing h (m)
    and offset (m, outward from the surface: the level of the distance field). It is closed on
    the ground by a cap at z ~ 0 (ground_cap finds it)."""

    vertices: np.ndarray
    faces: np.ndarray
    spacing_m: float
    offset_m: float

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def surface_samples(mesh: trimesh.Trimesh, spacing: float, seed: int = 0) -> np.ndarray:
    """Points (P, 3) on every face of ``mesh``: its vertices, its centroids and random points at
    a mean spacing of ``spacing`` (m). Deterministic for a seed."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    rng = np.random.default_rng(seed)
    counts = np.floor(areas / spacing**2 + rng.random(len(areas))).astype(np.int64)
    random = random_points(tri[np.repeat(np.arange(len(tri)), counts)], rng)
    return np.concatenate([np.asarray(mesh.vertices, dtype=np.float64), tri.mean(axis=1), random])


def random_points(tri: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One point (K, 3) uniform on each triangle (K, 3, 3) (two uniform draws of K each)."""
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    flip = r1 + r2 > 1.0
    r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
    return tri[:, 0] + r1[:, None] * (tri[:, 1] - tri[:, 0]) + r2[:, None] * (tri[:, 2] - tri[:, 0])


@dataclass(frozen=True)
class ExteriorGrid:
    """The space outside a target on a grid: point (i, j, k) lies at origin + (i, j, k) * spacing
    (m; k = 0 on the ground); distance (I, J, K) float32 to the surface (m, exact within
    ``level`` + 2 spacings, that value beyond); exterior (I, J, K) bool: farther than ``level``
    and connected to the top or the sides of the grid."""

    origin: np.ndarray
    spacing_m: float
    level_m: float
    distance: np.ndarray
    exterior: np.ndarray


def exterior_grid(mesh: trimesh.Trimesh, level_m: float, spacing_m: float, seed: int = 0
                  ) -> ExteriorGrid:
    """The exterior of ``mesh`` (see ExteriorGrid) at distance ``level_m`` (m, at least the
    spacing, so that the surface seals), on a grid of spacing ``spacing_m`` (grown if the grid
    would exceed MAX_GRID_POINTS), padded by the level and three spacings around the target's
    bounds and above it. Distances are to dense surface samples (SAMPLES_PER_H2)."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    h = float(spacing_m)
    while True:
        pad = level_m + 3 * h
        origin = np.array([lo[0] - pad, lo[1] - pad, 0.0])
        shape = np.ceil((np.array([hi[0] + pad, hi[1] + pad, max(hi[2], 0.0) + pad]) - origin)
                        / h).astype(np.int64) + 1
        if np.prod(shape) <= MAX_GRID_POINTS:
            break
        h *= (np.prod(shape) / MAX_GRID_POINTS) ** (1 / 3) * 1.01
    if h > spacing_m:
        log.info("exterior grid spacing %.3g m (not %.3g m): the grid holds %d points",
                 h, spacing_m, MAX_GRID_POINTS)
    level = max(float(level_m), h)
    samples = surface_samples(mesh, h / math.sqrt(SAMPLES_PER_H2), seed)
    samples = samples[samples[:, 2] >= -2 * level]
    # distance to the samples, exactly in a band around the surface and 'far' beyond
    index = np.round((samples - origin) / h).astype(np.int64)
    index = index[np.all((index >= 0) & (index < shape), axis=1)]
    near = np.zeros(tuple(shape), dtype=bool)
    near[tuple(index.T)] = True
    band = ndimage.binary_dilation(near, iterations=math.ceil(level / h) + 2)
    distance = np.full(tuple(shape), level + 2.0 * h, dtype=np.float32)
    points = np.argwhere(band)
    d, _ = cKDTree(samples).query(origin + points * h, workers=-1)
    distance[tuple(points.T)] = d
    labels, _ = ndimage.label(distance > level)
    border = np.unique(np.concatenate([
        labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(), labels[:, -1].ravel(),
        labels[:, :, -1].ravel()]))
    exterior = np.isin(labels, border[border > 0])
    return ExteriorGrid(origin=origin, spacing_m=h, level_m=level, distance=distance,
                        exterior=exterior)


def outer_proxy(mesh: trimesh.Trimesh, offset_m: float, spacing_m: float, seed: int = 0
                ) -> Proxy:
    """Closed proxy of the outer surface of ``mesh`` (see the module doc): the level set at
    ``offset_m`` (m) of the exterior's distance to the surface (exterior_grid). Raises
    ValueError when the proxy is empty."""
    from skimage.measure import marching_cubes

    grid = exterior_grid(mesh, offset_m, spacing_m, seed)
    h, level = grid.spacing_m, grid.level_m
    field = np.where(grid.exterior, grid.distance - level, -level).astype(np.float32)
    field[:, :, 0] = np.maximum(field[:, :, 0], 1e-3 * h)  # the ground layer is outside
    if not (field < 0).any():
        raise ValueError("the proxy is empty")
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(h, h, h),
                                        allow_degenerate=False)
    proxy = trimesh.Trimesh(verts + grid.origin, faces, process=False)
    if proxy.volume < 0:  # outward is towards the exterior (positive field)
        proxy.invert()
    proxy.merge_vertices()
    return Proxy(vertices=np.asarray(proxy.vertices), faces=np.asarray(proxy.faces, np.int64),
                 spacing_m=h, offset_m=level)


def ground_cap(vertices: np.ndarray, faces: np.ndarray, height_m: float) -> np.ndarray:
    """Faces (F,) of a mesh (V, 3), (F, 3) that close it on the ground: facing down
    (n_z < -0.9) with every corner below ``height_m``."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    down = normal[:, 2] < -0.9 * np.where(length > 0, length, np.inf)
    return down & np.all(tri[:, :, 2] < height_m, axis=1)


def ground_faces(mesh: trimesh.Trimesh, diagonal: float) -> np.ndarray:
    """Mask (F,) of faces that face down (n_z < -0.9) and lie on z = 0 (within 1e-3 diagonal)."""
    tolerance = GROUND_TOLERANCE * diagonal
    normals = mesh.face_normals
    on_ground = np.all(np.abs(mesh.vertices[mesh.faces][:, :, 2]) <= tolerance, axis=1)
    return (normals[:, 2] < GROUND_NORMAL_Z) & on_ground

"""Patch generation: split a surface into well-shaped, nearly uniform triangles (the patches).

Pure functions over numpy arrays and trimesh meshes. The work is done by pymeshlab's isotropic
explicit remeshing (the role the Bubble Mesh plays in the paper), with an absolute target edge
length ``L = sqrt(4 A / (sqrt(3) N))`` (the edge of an equilateral triangle of area ``A / N``),
re-run with a corrected ``L`` until the face count is within a tolerance of the target.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import pymeshlab
import trimesh

log = logging.getLogger(__name__)

#: Inputs with more than this many times the target face count are decimated first.
DECIMATE_ABOVE = 20
#: ... down to this many times the target face count.
DECIMATE_TO = 10
#: Inputs with longer edges than this fraction of the target edge length are split first ...
REFINE_TO = 0.5
#: ... into at most this many faces (longer edges stay where more would be needed)
REFINE_BUDGET = 2_000_000
#: After the feature-preserving pass, faces with a smaller angle (deg) than this, or an area
#: outside [BAD_AREA_LO, BAD_AREA_HI] times the target area, are remeshed again (with their
#: neighbours) without feature preservation: details smaller than L cannot be kept by
#: well-shaped triangles of edge L, so they are smoothed there, and only there.
BAD_ANGLE_DEG = 25.0
BAD_AREA_LO = 0.3
BAD_AREA_HI = 3.0
#: ... this many times.
REPAIR_ROUNDS = 1
#: Edges shorter than this fraction of L are collapsed afterwards (needle slivers, mostly on
#: open boundaries, which the remesher keeps as features).
COLLAPSE_BELOW = 0.3
#: Iterations of the final feature-preserving relaxation pass.
RELAX_ITERATIONS = 3
#: What a patch mesh must meet (quality_shortfalls): face count within this fraction of the
#: request, area CV at most, mean smallest angle at least (deg), and fewer than this share of
#: faces with an angle below SLIVER_ANGLE_DEG.
COUNT_TOLERANCE = 0.10
MAX_AREA_CV = 0.5
MIN_MEAN_MIN_ANGLE_DEG = 40.0
SLIVER_ANGLE_DEG = 15.0
MAX_SLIVER_SHARE = 0.01


@dataclass(frozen=True)
class RemeshResult:
    """Patch mesh and how it was made.

    vertices: (V, 3) float64, faces: (N, 3) int64; face i is patch i.
    """

    vertices: np.ndarray
    faces: np.ndarray
    edge_length: float  # target edge length of the last pass (m)
    passes: int
    decimated_from: int | None  # input face count when the input was decimated first
    quality: dict[str, float] = field(default_factory=dict)

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def target_edge_length(area: float, n_faces: int) -> float:
    """Edge length (m) of an equilateral triangle of area ``area / n_faces`` (area in m^2)."""
    return math.sqrt(4.0 * area / (math.sqrt(3.0) * n_faces))


def triangle_quality(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Shape statistics of a triangle mesh: vertices (V, 3), faces (N, 3).

    Returns area_cv (std/mean of face areas), min_angle_deg, min_angle_p01_deg (1st percentile of
    each face's smallest angle), mean_min_angle_deg, sliver_share (share of faces whose smallest
    angle is below SLIVER_ANGLE_DEG).
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    areas = _areas(tri)
    min_angles = np.degrees(_min_angles(tri))
    mean_area = float(areas.mean()) if len(areas) else 0.0
    return {
        "area_cv": float(areas.std() / mean_area) if mean_area > 0 else float("nan"),
        "min_angle_deg": float(min_angles.min()) if len(min_angles) else float("nan"),
        "min_angle_p01_deg": float(np.percentile(min_angles, 1))
        if len(min_angles)
        else float("nan"),
        "mean_min_angle_deg": float(min_angles.mean()) if len(min_angles) else float("nan"),
        "sliver_share": float(np.mean(min_angles < SLIVER_ANGLE_DEG))
        if len(min_angles)
        else float("nan"),
    }


def quality_shortfalls(n_faces: int, n_target: int, quality: dict[str, float]) -> list[str]:
    """What a patch mesh of ``n_faces`` faces with ``quality`` (see triangle_quality) misses of
    the patch targets (count within COUNT_TOLERANCE of ``n_target``, area CV, mean smallest
    angle, sliver share); empty when it meets them all."""
    misses = []
    if abs(n_faces - n_target) > COUNT_TOLERANCE * n_target:
        misses.append(f"{n_faces} patches for {n_target} requested")
    if not quality.get("area_cv", math.inf) <= MAX_AREA_CV:
        misses.append(f"area CV {quality.get('area_cv', math.nan):.2f} > {MAX_AREA_CV}")
    if not quality.get("mean_min_angle_deg", 0.0) >= MIN_MEAN_MIN_ANGLE_DEG:
        misses.append(f"mean smallest angle {quality.get('mean_min_angle_deg', math.nan):.1f} deg"
                      f" < {MIN_MEAN_MIN_ANGLE_DEG}")
    if not quality.get("sliver_share", 1.0) < MAX_SLIVER_SHARE:
        misses.append(f"{100 * quality.get('sliver_share', math.nan):.1f} % of patches have an "
                      f"angle below {SLIVER_ANGLE_DEG} deg")
    return misses


def _areas(tri: np.ndarray) -> np.ndarray:
    """Areas (N,) of triangles (N, 3, 3)."""
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _min_angles(tri: np.ndarray) -> np.ndarray:
    """Smallest interior angle (N,) in radians of triangles (N, 3, 3)."""
    angles = []
    for i in range(3):
        a = tri[:, (i + 1) % 3] - tri[:, i]
        b = tri[:, (i + 2) % 3] - tri[:, i]
        na = np.linalg.norm(a, axis=1)
        nb = np.linalg.norm(b, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("ij,ij->i", a, b) / (na * nb)
        angles.append(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0)))
    return np.min(angles, axis=0)


def remesh_patches(
    mesh: trimesh.Trimesh,
    n_target: int,
    tolerance: float = 0.10,
    max_passes: int = 6,
    iterations: int = 8,
    feature_deg: float = 80.0,
) -> RemeshResult:
    """Remesh ``mesh`` into about ``n_target`` nearly equilateral triangles of nearly equal area.

    Features sharper than ``feature_deg`` and open boundaries are preserved, vertices are
    reprojected onto the input surface; where that leaves badly shaped faces (details smaller
    than L) those are remeshed without features and short edges collapsed (see _remesh_once),
    which smooths such details away. The edge length is corrected (face count ~ 1 / L^2) and
    the remeshing re-run from the input (with a stronger correction where the count did not
    move, and by bisection where it would leave the lengths that bracket the target), at most
    ``max_passes`` times, until the count is within ``tolerance`` (relative) of ``n_target``;
    the pass closest to the target is kept; a pass that collapses the mesh away counts as too
    coarse.
    Deterministic: the same input gives the same output.
    """
    if n_target < 1:
        raise ValueError(f"n_target must be positive, not {n_target}")
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    area = float(mesh.area)
    if not area > 0:
        raise ValueError("cannot remesh a surface of zero area")

    decimated_from = None
    src_v, src_f = vertices, faces
    if len(faces) > DECIMATE_ABOVE * n_target:
        decimated_from = len(faces)
        src_v, src_f = decimate(vertices, faces, DECIMATE_TO * n_target)
        src_f = src_f.astype(np.int32)
        log.info("decimated %d faces to %d before remeshing", decimated_from, len(src_f))

    length = target_edge_length(area, n_target)
    # a coarse input (a 12-triangle box, a regular icosphere) is first split exactly, so that the
    # remesher reaches its target by collapsing and the face count varies smoothly with L
    src_v, src_f, _ = subdivide_within(src_v, src_f, REFINE_TO * length, REFINE_BUDGET)
    src_f = src_f.astype(np.int32)
    best: tuple[float, np.ndarray, np.ndarray, float] | None = None
    passes = 0
    previous = -1
    gain = 0.5
    too_fine, too_coarse = 0.0, math.inf  # edge lengths known to give too many / too few faces
    for passes in range(1, max_passes + 1):
        try:
            v, f = _remesh_once(src_v, src_f, length, iterations, feature_deg)
        except pymeshlab.PyMeshLabException as exc:  # a pass that collapsed the mesh away
            log.debug("remesh pass %d at L = %.4g m failed: %s", passes, length, exc)
            v, f = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
        error = abs(len(f) - n_target) / n_target
        log.debug(
            "remesh pass %d: L = %.4g m -> %d faces (target %d)", passes, length, len(f), n_target
        )
        if best is None or error < best[0]:
            best = (error, v, f, length)
        if error <= tolerance:
            break
        # count ~ 1 / L^2; the remesher leaves edges within [4/5, 4/3] L alone, so a correction
        # that did not move the count is made stronger
        if previous >= 0 and abs(len(f) - previous) < 0.02 * n_target:
            gain *= 2.0
        previous = len(f)
        if len(f) > n_target:
            too_fine = max(too_fine, length)
        else:
            too_coarse = min(too_coarse, length)
        step = length * max(len(f) / n_target, 0.25) ** gain  # no faces at all: halve L
        if not too_fine < step < too_coarse:  # the step leaves the bracket: bisect (in log L)
            step = math.sqrt(too_fine * too_coarse)
        length = step
    assert best is not None
    _, v, f, length = best
    if len(f) == 0:
        raise ValueError("the remesher left no faces")
    return RemeshResult(
        vertices=v,
        faces=f,
        edge_length=length,
        passes=passes,
        decimated_from=decimated_from,
        quality=triangle_quality(v, f),
    )


def subdivide_within(vertices: np.ndarray, faces: np.ndarray, max_edge: float, budget: int
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """Split faces (exactly: new vertices on the old faces) until no edge of (V, 3), (F, 3) is
    longer than ``max_edge`` (m), or, where that would give more than ``budget`` faces, than
    the shortest edge (grown by 1.25 at a time) that keeps within it. Each face splits into 4
    as often as its longest edge needs. Returns float64 vertices, int64 faces and the edge
    limit reached (max_edge when nothing needed splitting)."""
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    longest = np.max(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2), axis=1)
    edge = float(max_edge)
    for _ in range(200):
        if not edge > 0 or edge >= longest.max():
            break
        splits = np.ceil(np.log2(np.maximum(longest / edge, 1.0)))
        if np.sum(4.0**splits) <= budget:
            sv, sf = trimesh.remesh.subdivide_to_size(v, f, max_edge=edge, max_iter=60)
            if len(sf) <= budget:
                return np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int64), edge
        edge *= 1.25
    return v, f, edge


def drop_faces(result: RemeshResult, drop: np.ndarray) -> RemeshResult:
    """``result`` without the faces ``drop`` (F,) bool (unreferenced vertices removed), its
    quality measured again."""
    faces = result.faces[~drop]
    used, inverse = np.unique(faces, return_inverse=True)
    vertices, faces = result.vertices[used], inverse.reshape(faces.shape)
    return dataclasses.replace(result, vertices=vertices, faces=faces,
                               quality=triangle_quality(vertices, faces))


def decimate(vertices: np.ndarray, faces: np.ndarray, n_faces: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge-collapse decimation of (V, 3), (F, 3) to about ``n_faces`` faces, keeping
    boundaries and topology. Returns float64 vertices and int64 faces."""
    ms = _meshset(vertices, faces)
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(n_faces),
        qualitythr=0.5,
        preserveboundary=True,
        preservetopology=True,
        planarquadric=True,
        autoclean=True,
    )
    return _arrays(ms)


def decimate_to(vertices: np.ndarray, faces: np.ndarray, n_faces: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``n_faces`` faces from (V, 3), (F, 3), whatever the topology: quadric decimation
    keeping topology and boundaries first; where that stops short (a soup of small parts
    cannot be simplified so), quadric decimation free to close holes and remove parts; then
    vertex clustering on a grid that shrinks until the count fits. float64 / int64 arrays."""
    v, f = decimate(vertices, faces, n_faces)
    if len(f) > n_faces:
        ms = _meshset(v, f)
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(n_faces), qualitythr=0.3, preserveboundary=False,
            preservetopology=False, planarquadric=True, autoclean=True)
        v, f = _arrays(ms)
    cell = 0.5
    while len(f) > n_faces:
        ms = _meshset(v, f)
        ms.meshing_decimation_clustering(threshold=pymeshlab.PercentageValue(cell))
        v, f = _arrays(ms)
        cell *= 1.5
    return v, f


def _meshset(
    v: np.ndarray, f: np.ndarray, face_scalar: np.ndarray | None = None
) -> pymeshlab.MeshSet:
    ms = pymeshlab.MeshSet()
    extra = {} if face_scalar is None else {"f_scalar_array": np.asarray(face_scalar, np.float64)}
    ms.add_mesh(
        pymeshlab.Mesh(
            vertex_matrix=np.ascontiguousarray(v, dtype=np.float64),
            face_matrix=np.ascontiguousarray(f, dtype=np.int32),
            **extra,
        )
    )
    return ms


def _arrays(ms: pymeshlab.MeshSet) -> tuple[np.ndarray, np.ndarray]:
    ms.meshing_remove_unreferenced_vertices()
    out = ms.current_mesh()
    return (
        np.array(out.vertex_matrix(), dtype=np.float64),
        np.array(out.face_matrix(), dtype=np.int64),
    )


def _isotropic(
    ms: pymeshlab.MeshSet, length: float, iterations: int, feature_deg: float, selected: bool
) -> None:
    ms.meshing_isotropic_explicit_remeshing(
        iterations=iterations,
        adaptive=False,
        selectedonly=selected,
        targetlen=pymeshlab.PureValue(length),
        featuredeg=feature_deg,
        checksurfdist=False,
        reprojectflag=True,
    )


def _remesh_once(
    v: np.ndarray, f: np.ndarray, length: float, iterations: int, feature_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """One remeshing at edge length ``length``: a feature-preserving isotropic pass, local
    repair of the badly shaped faces without features, short-edge collapse, a short
    feature-preserving relaxation and a last collapse."""
    ms = _meshset(v, f)
    _isotropic(ms, length, iterations, feature_deg, selected=False)
    v, f = _arrays(ms)
    target_area = math.sqrt(3.0) / 4.0 * length**2
    for _ in range(REPAIR_ROUNDS):
        tri = v[f]
        areas = _areas(tri)
        bad = (
            (np.degrees(_min_angles(tri)) < BAD_ANGLE_DEG)
            | (areas < BAD_AREA_LO * target_area)
            | (areas > BAD_AREA_HI * target_area)
        )
        if not bad.any():
            break
        ms = _meshset(v, f, bad.astype(np.float64))
        ms.compute_selection_by_condition_per_face(condselect="fq > 0.5")
        ms.apply_selection_dilatation()
        _isotropic(ms, length, iterations, 180.0, selected=True)
        v, f = _arrays(ms)
    v, f = collapse_short_edges(v, f, COLLAPSE_BELOW * length)
    ms = _meshset(v, f)
    _isotropic(ms, length, RELAX_ITERATIONS, feature_deg, selected=False)
    v, f = _arrays(ms)
    v, f = collapse_short_edges(v, f, COLLAPSE_BELOW * length)
    ms = _meshset(v, f)
    return _arrays(ms)


def _max_cos(p: np.ndarray) -> np.ndarray:
    """Cosine (k,) of the smallest angle of triangles (k, 3, 3)."""
    best = np.full(len(p), -1.0)
    for i in range(3):
        a = p[:, (i + 1) % 3] - p[:, i]
        b = p[:, (i + 2) % 3] - p[:, i]
        norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300
        best = np.maximum(best, np.einsum("ij,ij->i", a, b) / norms)
    return best


def collapse_short_edges(
    vertices: np.ndarray,
    faces: np.ndarray,
    min_length: float,
    sweeps: int = 8,
    min_dot: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges shorter than ``min_length`` (m) of a triangle mesh, vertices (V, 3) and
    faces (F, 3), onto one of their endpoints: the one that gives the best smallest angle.

    A collapse is skipped where it would break manifoldness (the link condition), pinch an open
    boundary, or turn a face by more than ``arccos(min_dot)``; an edge with one endpoint on an
    open boundary collapses onto that endpoint, so boundaries keep their vertex positions.
    Unreferenced vertices are left in place. Deterministic.
    """
    v = np.array(vertices, dtype=np.float64)
    f = np.array(faces, dtype=np.int64)
    alive = np.ones(len(f), dtype=bool)
    for _ in range(sweeps):
        if _collapse_sweep(v, f, alive, min_length, min_dot) == 0:
            break
    return v, f[alive]


def _collapse_sweep(v: np.ndarray, f: np.ndarray, alive: np.ndarray, min_length: float,
                    min_dot: float) -> int:
    """One sweep of collapse_short_edges over the ``alive`` (F,) faces of ``f`` (F, 3), shortest
    edge first, no vertex moved twice; changes ``f`` and ``alive`` in place and returns the
    number of edges collapsed."""
    index = np.nonzero(alive)[0]
    live = f[index]
    edges = np.sort(np.concatenate([live[:, [0, 1]], live[:, [1, 2]], live[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = np.zeros(len(v), dtype=bool)
    border[unique[counts == 1].ravel()] = True
    lengths = np.linalg.norm(v[unique[:, 0]] - v[unique[:, 1]], axis=1)
    candidates = np.nonzero((lengths < min_length) & (counts <= 2))[0]
    if len(candidates) == 0:
        return 0
    candidates = candidates[np.argsort(lengths[candidates], kind="stable")]
    vertex_faces: dict[int, set[int]] = defaultdict(set)
    for fi, tri in zip(index.tolist(), live.tolist(), strict=True):
        for x in tri:
            vertex_faces[x].add(fi)
    touched: set[int] = set()
    done = 0
    for ei in candidates.tolist():
        a, b = (int(x) for x in unique[ei])
        if a in touched or b in touched:
            continue
        collapse = _edge_collapse(v, f, vertex_faces, (a, b), counts[ei], border, min_dot)
        if collapse is None:
            continue
        keep, ring, shared, near = collapse
        drop = b if keep == a else a
        for fi in ring:
            f[fi][f[fi] == drop] = keep
        alive[list(shared)] = False
        vertex_faces[keep] = set(ring)
        touched.update(near)
        done += 1
    return done


def _edge_collapse(v: np.ndarray, f: np.ndarray, vertex_faces: dict[int, set[int]],
                   edge: tuple[int, int], uses: int, border: np.ndarray, min_dot: float
                   ) -> tuple[int, list[int], set[int], set[int]] | None:
    """How to collapse ``edge`` (a, b), used by ``uses`` faces, if it may be: the endpoint kept,
    the faces (ring) that keep a changed corner, the faces (shared) that vanish and the
    vertices near it (its endpoints and their neighbours); None where the collapse would break
    the link condition, pinch a boundary (``border`` (V,) bool) or turn a face too far."""
    a, b = edge
    fa, fb = vertex_faces[a], vertex_faces[b]
    shared = fa & fb
    if len(shared) != uses:
        return None
    ring_a = set(f[list(fa)].ravel().tolist()) - {a}
    ring_b = set(f[list(fb)].ravel().tolist()) - {b}
    opposite = set(f[list(shared)].ravel().tolist()) - {a, b}
    if ring_a & ring_b != opposite:
        return None
    if border[a] and border[b] and uses != 1:
        return None
    if border[a] != border[b]:
        options = [a] if border[a] else [b]
    else:
        options = [a, b]
    ring = sorted((fa | fb) - shared)
    if not ring:
        return None
    keep = _best_endpoint(v, f[ring], edge, options, min_dot)
    if keep is None:
        return None
    return keep, ring, shared, ring_a | ring_b | {a, b}


def _best_endpoint(v: np.ndarray, old: np.ndarray, edge: tuple[int, int], options: list[int],
                   min_dot: float) -> int | None:
    """The endpoint of ``options`` to collapse ``edge`` (a, b) onto that leaves the faces
    ``old`` (K, 3) with the best smallest angle, none degenerate or turned by more than
    ``arccos(min_dot)``; None when no endpoint qualifies."""
    a, b = edge
    old_n = np.cross(v[old[:, 1]] - v[old[:, 0]], v[old[:, 2]] - v[old[:, 0]])
    old_n /= np.linalg.norm(old_n, axis=1, keepdims=True) + 1e-300
    best: tuple[float, int] | None = None
    for keep in options:
        new = np.where((old == a) | (old == b), keep, old)
        p = v[new]
        normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        norm = np.linalg.norm(normal, axis=1)
        if np.any(norm <= 0):
            continue
        if np.einsum("ij,ij->i", normal / norm[:, None], old_n).min() < min_dot:
            continue
        score = float(_max_cos(p).max())
        if best is None or score < best[0]:
            best = (score, keep)
    return None if best is None else best[1]


def surface_distance(
    source: trimesh.Trimesh, target: trimesh.Trimesh, n_samples: int = 20000
) -> dict[str, float]:
    """Distance (m) from ``source`` (its vertices, edges and ``n_samples`` face samples) to the
    surface of ``target``, by pymeshlab: median, p90, mean and max (the one-sided Hausdorff
    distance)."""
    ms = pymeshlab.MeshSet()
    for mesh in (source, target):
        ms.add_mesh(
            pymeshlab.Mesh(
                vertex_matrix=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
                face_matrix=np.ascontiguousarray(mesh.faces, dtype=np.int32),
            )
        )
    scale = float(np.linalg.norm(np.ptp(np.vstack([source.vertices, target.vertices]), axis=0)))
    result = ms.get_hausdorff_distance(
        sampledmesh=0,
        targetmesh=1,
        savesample=True,
        samplevert=True,
        sampleedge=True,
        sampleface=True,
        samplenum=int(n_samples),
        maxdist=pymeshlab.PureValue(max(scale, 1e-12)),
    )
    distance = ms.mesh(2).vertex_scalar_array()  # the samples, their distances as quality
    return {
        "median": float(np.median(distance)),
        "p90": float(np.percentile(distance, 90)),
        "mean": float(result["mean"]),
        "max": float(result["max"]),
    }

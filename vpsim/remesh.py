"""Patch generation: split a surface into well-shaped, nearly uniform triangles (the patches).

Pure functions over numpy arrays and trimesh meshes. The work is done by pymeshlab's isotropic
explicit remeshing (the role the Bubble Mesh plays in the paper), with an absolute target edge
length ``L = sqrt(4 A / (sqrt(3) N))`` (the edge of an equilateral triangle of area ``A / N``),
re-run with a corrected ``L`` until the face count is within a tolerance of the target.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pymeshlab
import trimesh

log = logging.getLogger(__name__)

#: Inputs with more than this many times the target face count are decimated first.
DECIMATE_ABOVE = 20
#: ... down to this many times the target face count.
DECIMATE_TO = 10
#: Inputs with longer edges than this fraction of the target edge length are split first.
REFINE_TO = 0.5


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
    each face's smallest angle), mean_min_angle_deg.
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
    }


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
    max_passes: int = 4,
    iterations: int = 8,
    feature_deg: float = 80.0,
) -> RemeshResult:
    """Remesh ``mesh`` into about ``n_target`` nearly equilateral triangles of nearly equal area.

    Features sharper than ``feature_deg`` and open boundaries are preserved, vertices are
    reprojected onto the input surface. The edge length is corrected (face count ~ 1 / L^2) and
    the remeshing re-run from the input (with a stronger correction where the count did not
    move), at most ``max_passes`` times, until the count is within
    ``tolerance`` (relative) of ``n_target``; the pass closest to the target is kept.
    Deterministic: the same input gives the same output.
    """
    if n_target < 1:
        raise ValueError(f"n_target must be positive, not {n_target}")
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
    area = float(mesh.area)
    if not area > 0:
        raise ValueError("cannot remesh a surface of zero area")

    base = pymeshlab.MeshSet()
    base.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    decimated_from = None
    if len(faces) > DECIMATE_ABOVE * n_target:
        decimated_from = len(faces)
        base.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(DECIMATE_TO * n_target),
            qualitythr=0.5,
            preserveboundary=True,
            preservetopology=True,
            planarquadric=True,
            autoclean=True,
        )
        log.info(
            "decimated %d faces to %d before remeshing",
            decimated_from,
            base.current_mesh().face_number(),
        )
    src = base.current_mesh()
    src_v, src_f = src.vertex_matrix(), src.face_matrix()

    length = target_edge_length(area, n_target)
    # a coarse input (a 12-triangle box, a regular icosphere) is first split exactly, so that the
    # remesher reaches its target by collapsing and the face count varies smoothly with L
    edges = np.linalg.norm(src_v[src_f] - src_v[np.roll(src_f, 1, axis=1)], axis=2)
    if edges.max() > REFINE_TO * length:
        src_v, src_f = trimesh.remesh.subdivide_to_size(
            src_v, src_f, max_edge=REFINE_TO * length, max_iter=20
        )
        src_f = src_f.astype(np.int32)
    best: tuple[float, np.ndarray, np.ndarray, float] | None = None
    passes = 0
    previous = -1
    gain = 0.5
    for passes in range(1, max_passes + 1):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=src_v, face_matrix=src_f))
        ms.meshing_isotropic_explicit_remeshing(
            iterations=iterations,
            adaptive=False,
            targetlen=pymeshlab.PureValue(length),
            featuredeg=feature_deg,
            checksurfdist=False,
            reprojectflag=True,
        )
        ms.meshing_remove_unreferenced_vertices()
        out = ms.current_mesh()
        v = np.array(out.vertex_matrix(), dtype=np.float64)
        f = np.array(out.face_matrix(), dtype=np.int64)
        error = abs(len(f) - n_target) / n_target
        log.debug(
            "remesh pass %d: L = %.4g m -> %d faces (target %d)", passes, length, len(f), n_target
        )
        if best is None or error < best[0]:
            best = (error, v, f, length)
        if error <= tolerance or len(f) == 0:
            break
        # count ~ 1 / L^2; the remesher leaves edges within [4/5, 4/3] L alone, so a correction
        # that did not move the count is made stronger
        if previous >= 0 and abs(len(f) - previous) < 0.02 * n_target:
            gain *= 2.0
        previous = len(f)
        length *= (len(f) / n_target) ** gain
    assert best is not None
    _, v, f, length = best
    return RemeshResult(
        vertices=v,
        faces=f,
        edge_length=length,
        passes=passes,
        decimated_from=decimated_from,
        quality=triangle_quality(v, f),
    )


def surface_distance(
    source: trimesh.Trimesh, target: trimesh.Trimesh, n_samples: int = 20000
) -> tuple[float, float]:
    """Largest and mean distance (m) from ``source`` (its vertices, edges and ``n_samples`` face
    samples) to the surface of ``target``: the one-sided Hausdorff distance, by pymeshlab."""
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
        samplevert=True,
        sampleedge=True,
        sampleface=True,
        samplenum=int(n_samples),
        maxdist=pymeshlab.PureValue(max(scale, 1e-12)),
    )
    return float(result["max"]), float(result["mean"])

"""Repairing a mesh in the world frame: duplicate vertices, degenerate and duplicate faces,
unreferenced vertices, a consistent winding and outward normals (closed parts by their volume,
open surfaces by their area-weighted normals)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import csgraph

from vpsim.scene import exterior

log = logging.getLogger(__name__)


@dataclass
class Repaired:
    """A repaired, geometry-only mesh and how its faces relate to the input's.

    face_index (F,): input face of each face; flipped (F,): whether its winding was reversed.
    """

    mesh: trimesh.Trimesh
    repairs: list[str]
    face_index: np.ndarray
    flipped: np.ndarray

    def without_faces(self, drop: np.ndarray) -> Repaired:
        """The repaired mesh without the faces in ``drop`` (F,) bool; the face index follows."""
        if not drop.any():
            return self
        mesh = self.mesh.copy()
        mesh.update_faces(~drop)
        mesh.remove_unreferenced_vertices()
        return Repaired(mesh=mesh, repairs=self.repairs, face_index=self.face_index[~drop],
                        flipped=self.flipped[~drop])


def repair(mesh: trimesh.Trimesh) -> Repaired:
    """Repair what can be repaired on a geometry-only copy; says what was done.

    Merges duplicate vertices (by position), removes degenerate and duplicate faces and
    unreferenced vertices, makes the winding consistent and points the normals outward (closed
    components: by their volume; open surfaces: away from the centroid, on area average).
    """
    done: list[str] = []
    work = trimesh.Trimesh(
        np.asarray(mesh.vertices, dtype=np.float64),
        np.asarray(mesh.faces, dtype=np.int64),
        process=False,
    )
    face_index = np.arange(len(work.faces))
    n = len(work.vertices)
    work.remove_unreferenced_vertices()
    unreferenced = n - len(work.vertices)
    n = len(work.vertices)
    work.merge_vertices(merge_tex=True, merge_norm=True)
    if len(work.vertices) < n:
        done.append(f"merged {n - len(work.vertices)} duplicate vertices")
    keep = work.nondegenerate_faces(height=None)
    if not keep.all():
        work.update_faces(keep)
        face_index = face_index[keep]
        done.append(f"removed {int(np.count_nonzero(~keep))} degenerate faces")
    keep = np.zeros(len(work.faces), dtype=bool)
    keep[work.unique_faces()] = True
    if not keep.all():
        work.update_faces(keep)
        face_index = face_index[keep]
        done.append(f"removed {int(np.count_nonzero(~keep))} duplicate faces")
    n = len(work.vertices)
    work.remove_unreferenced_vertices()
    unreferenced += n - len(work.vertices)
    if unreferenced:
        done.append(f"removed {unreferenced} unreferenced vertices")
    flipped = np.zeros(len(work.faces), dtype=bool)
    if len(work.faces):
        flip = fix_winding(work)
        if flip.any():
            done.append(f"fixed winding of {int(np.count_nonzero(flip))} faces")
        flipped ^= flip
        flip = fix_outward(work)
        if flip.any():
            done.append(f"fixed normals (inverted {int(np.count_nonzero(flip))} faces)")
        flipped ^= flip
    for line in done:
        log.info("repair: %s", line)
    return Repaired(mesh=work, repairs=done, face_index=face_index, flipped=flipped)


def _face_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (P,), (P,) of faces sharing a manifold edge (one used by exactly two faces), and
    whether each pair is wound consistently. Non-manifold edges (parts of a soup that touch) do
    not pair their faces: winding does not carry across them."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    forward = edges[:, 0] < edges[:, 1]
    key = np.sort(edges, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner, forward = key[order], owner[order], forward[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    before = np.concatenate([[False], same[:-1]])  # the edge also precedes the pair
    after = np.concatenate([same[1:], [False]])  # ... or follows it
    i = np.flatnonzero(same & ~before & ~after)
    # consistent neighbours traverse their shared edge in opposite directions
    return owner[i], owner[i + 1], forward[i] != forward[i + 1]


def fix_winding(mesh: trimesh.Trimesh) -> np.ndarray:
    """Make the winding consistent within each connected component; returns the mask (F,) of
    faces flipped.

    Over a breadth-first spanning forest of the edge-adjacent faces (one tree per component, all
    hung from a virtual root), a face is flipped when the path to its tree's root crosses an odd
    number of inconsistent pairs; in each component, the smaller (by area) set of faces is
    flipped. Vectorised: the parity comes from two shortest-path runs on the forest.
    """
    faces = np.asarray(mesh.faces)
    a, b, consistent = _face_pairs(faces)
    n = len(faces)
    if consistent.all():
        return np.zeros(n, dtype=bool)
    graph = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    n_comp, labels = csgraph.connected_components(graph, directed=False)
    # the virtual root n joins the first face of each component
    first = np.full(n_comp, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    rows = np.concatenate([a, b, np.full(n_comp, n)])
    cols = np.concatenate([b, a, first])
    odd = np.concatenate([~consistent, ~consistent, np.zeros(n_comp, dtype=bool)])
    whole = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    tree = csgraph.breadth_first_tree(whole, n, directed=False).tocoo()
    # tree edge weights: 1 for an odd (inconsistent) pair, 2 for a consistent one
    parity = sparse.coo_matrix((2 - odd.astype(np.int8), (rows, cols)), shape=(n + 1, n + 1))
    parity = parity.tocsr()
    weight = np.asarray(parity[tree.row, tree.col]).ravel()
    depth_tree = sparse.coo_matrix((np.ones(len(tree.row)), (tree.row, tree.col)),
                                   shape=(n + 1, n + 1))
    weight_tree = sparse.coo_matrix((weight, (tree.row, tree.col)), shape=(n + 1, n + 1))
    depth = csgraph.dijkstra(depth_tree, directed=False, indices=n)
    weighted = csgraph.dijkstra(weight_tree, directed=False, indices=n)
    # a path of d edges and weight w crosses 2 d - w odd pairs
    flip = (np.rint(2 * depth[:n] - weighted[:n]).astype(np.int64) % 2).astype(bool)
    areas = np.asarray(mesh.area_faces)
    flipped_area = np.bincount(labels, weights=areas * flip, minlength=n_comp)
    total_area = np.bincount(labels, weights=areas, minlength=n_comp)
    flip ^= (flipped_area > total_area / 2)[labels]
    if flip.any():
        new = faces.copy()
        new[flip] = new[flip][:, ::-1]
        mesh.faces = new
    return flip


def fix_outward(mesh: trimesh.Trimesh) -> np.ndarray:
    """Point normals outward; returns the mask (F,) of faces inverted.

    Closed components (every edge shared by exactly two faces) with negative volume are
    inverted; the open surfaces together are inverted when their area-weighted normals point
    towards their centroid on average.
    """
    faces = np.asarray(mesh.faces).copy()
    tri = mesh.triangles
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * normal
    labels, closed = exterior.parts(mesh)
    # signed volume by the divergence theorem, per component
    volume = np.bincount(labels, weights=np.einsum("ij,ij->i", tri[:, 0],
                                                   np.cross(tri[:, 1], tri[:, 2])) / 6.0,
                         minlength=len(closed))
    flip = (closed & (volume < 0))[labels]
    members = np.flatnonzero(~closed[labels])
    if len(members):
        vertices = np.asarray(mesh.vertices)
        centroid = vertices[np.unique(faces)].mean(axis=0)
        outward = np.einsum("ij,ij->", cross[members], tri[members].mean(axis=1) - centroid)
        if outward < 0:
            flip[members] = True
    if flip.any():
        faces[flip] = faces[flip][:, ::-1]
        mesh.faces = faces
    return flip

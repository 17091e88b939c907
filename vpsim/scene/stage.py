"""The scene stage: load a mesh file, normalise it into the world frame, repair it, split it into
patches and texture it for rendering.

World frame: right-handed, metres, Z up, the target resting on z = 0 and centred in x and y (the
bounding-box centre), unless ``keep_position``. Up-axis rotations (source -> world), all proper
(right-handed) rotations:

- ``up = "z"``: identity.
- ``up = "y"``: +90 deg about X: source +Y -> world +Z, source +Z -> world -Y, +X stays +X.
- ``up = "x"``: -90 deg about Y: source +X -> world +Z, source +Z -> world -X, +Y stays +Y.

Output folder: target.ply, patches.ply (face i is patch i), render.obj + render.mtl + texture.png,
preview.png, scene.json (see ``build_scene``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import csgraph

from vpsim.core import artifacts
from vpsim.core.artifacts import (
    check_outputs,
    current_record,
    output_digests,
    read_record,
    relative_path,
    settings_hash,
    write_bytes,
    write_json,
)
from vpsim.core.errors import InputError
from vpsim.core.settings import SceneSettings
from vpsim.scene import exterior, remesh, texture

log = logging.getLogger(__name__)

SCENE_SCHEMA = artifacts.SCENE_SCHEMA
SCENE_ALGORITHM_VERSION = 3  # bump when the scene stage's output for the same inputs changes
GROUND_NORMAL_Z = -0.9  # faces with n_z below this ...
GROUND_TOLERANCE = 1e-3  # ... and all vertices within this fraction of the diagonal of z = 0
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")
MAX_CLEAN_PARTS = 8  # a surface of more separate parts (of a patch or more) is patched through
#                      a proxy, and so is one with more than this share of its area in parts
MAX_SMALL_PART_SHARE = 0.05  # smaller than a patch (fewer are left out of a direct remesh)
DIRECT_SLIVER_LIMIT = 0.05  # a clean surface's direct patches are kept with up to this share
#                             of slivers (details thinner than a patch) if all else is met
PROXY_OFFSET = 0.5  # the proxy lies this many patch edges off the surface: thinner walls or
#                     narrower gaps than a patch cannot be patched with well-shaped triangles
PROXY_SPACING = 0.25  # proxy grid spacing, in patch edge lengths
PROXY_COUNT_TOLERANCE = 0.04  # the proxy's remesh aims closer (its cap is dropped afterwards)

_UP_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
}


# --------------------------------------------------------------------------------------------
# scene folder


@dataclass
class Scene:
    """A built scene folder, loaded.

    target: the ground-truth surface (world frame, repaired, ground-contact faces included);
    patches: face i is patch i (world frame, ground-contact faces excluded).
    """

    directory: Path
    info: dict
    target: trimesh.Trimesh
    patches: trimesh.Trimesh

    @cached_property
    def patch_corners(self) -> np.ndarray:
        """(N, 3, 3) float64 corners (m) of each patch, in the winding order of the face."""
        return np.asarray(self.patches.vertices, dtype=np.float64)[self.patches.faces]

    @cached_property
    def patch_centroids(self) -> np.ndarray:
        """(N, 3) float64 centroids (m)."""
        return self.patch_corners.mean(axis=1)

    @cached_property
    def patch_normals(self) -> np.ndarray:
        """(N, 3) float64 unit outward normals (right-hand rule on the corners)."""
        c = self.patch_corners
        n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(length > 0, length, 1.0)

    @cached_property
    def patch_areas(self) -> np.ndarray:
        """(N,) float64 areas (m^2)."""
        c = self.patch_corners
        return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)

    @property
    def n_patches(self) -> int:
        return int(len(self.patches.faces))

    @property
    def surface_summary(self) -> dict[str, Any]:
        """What scene.json says about the surface to cover, for plan.json and the report: how
        the patches were made ("direct" | "proxy"), their distance to the target (m: median,
        p90, max) and the faces dropped as never visible from outside (count, area in m^2, by
        reason)."""
        patches, hidden = self.info.get("patches", {}), self.info.get("hidden", {})
        distance = patches.get("distance_to_target_m") or {}
        return {
            "path": patches.get("path", "direct"),
            "distance_to_target_m": {k: distance.get(k) for k in ("median", "p90", "max")},
            "hidden_faces": hidden.get("n_faces", 0),
            "hidden_area_m2": hidden.get("area_m2", 0.0),
            "hidden_enclosed_faces": hidden.get("enclosed_faces", 0),
            "hidden_below_ground_faces": hidden.get("below_ground_faces", 0),
            "target_faces": self.info.get("repaired_faces"),
        }

    def path(self, key: str) -> Path:
        """Path of a mesh named in scene.json: "target", "patches" or "render"."""
        return self.directory / self.info[key]["mesh"]


def load_scene(path: Path) -> Scene:
    """Load a scene folder (or its scene.json); the patch order of patches.ply is kept."""
    path = Path(path)
    json_path = path / "scene.json" if path.is_dir() else path
    info = read_record(json_path, SCENE_SCHEMA, missing="no scene.json (run the scene stage first)")
    check_outputs(json_path, info)
    directory = json_path.parent
    meshes = []
    for key in ("target", "patches"):
        mesh_path = directory / info[key]["mesh"]
        if not mesh_path.is_file():
            raise InputError(f"the scene's {key} mesh is missing", mesh_path)
        meshes.append(trimesh.load(mesh_path, process=False, force="mesh"))
    return Scene(directory=directory, info=info, target=meshes[0], patches=meshes[1])


# --------------------------------------------------------------------------------------------
# loading


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Read a mesh file (OBJ, PLY, STL, OFF, glTF/GLB) into one triangle mesh, unprocessed.

    All geometry of the file is concatenated with its scene-graph transforms applied; texture
    visuals (UVs + image) are kept. Raises InputError naming the file for anything unusable.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("no such file", path)
    if not path.is_file():
        raise InputError("not a file", path)
    if path.stat().st_size == 0:
        raise InputError("the file is empty (0 bytes)", path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(
            f"unsupported mesh format {suffix or '(no suffix)'!r} (use {', '.join(MESH_SUFFIXES)})",
            path,
        )
    try:
        loaded = trimesh.load(path, force="scene", process=False)
        meshes = _scene_meshes(loaded)
    except InputError:
        raise
    except Exception as exc:  # trimesh raises many kinds on bad files
        raise InputError(
            f"not a readable mesh ({type(exc).__name__}: {_one_line(exc)})", path
        ) from exc
    meshes = [m for m in meshes if len(m.faces) > 0]
    if not meshes:
        raise InputError("the file has no triangles", path)
    if len(meshes) == 1:
        mesh = meshes[0]
    else:
        try:
            mesh = trimesh.util.concatenate(meshes)
        except Exception:  # incompatible visuals: keep the geometry only
            mesh = trimesh.util.concatenate(
                [trimesh.Trimesh(m.vertices, m.faces, process=False) for m in meshes]
            )
    if not np.all(np.isfinite(mesh.vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(mesh.vertices), axis=1)))
        noun = "vertex is" if bad == 1 else "vertices are"
        raise InputError(f"{bad} {noun} NaN or infinite", path)
    if not float(mesh.area) > 0:
        raise InputError("the surface has zero area", path)
    return mesh


@dataclass(frozen=True)
class MeshFiles:
    """The files a mesh file refers to (an OBJ's material libraries and their images, a glTF's
    buffers and images): ``found`` exist, ``missing`` (referring file, name) do not."""

    found: list[Path]
    missing: list[tuple[Path, str]]


def referenced_files(path: Path) -> MeshFiles:
    """Files referenced by the mesh file ``path`` (OBJ: mtllib and the maps of each material;
    glTF: buffer and image URIs that are not data URIs), resolved against their folder."""
    path = Path(path)
    found: list[Path] = []
    missing: list[tuple[Path, str]] = []

    def add(owner: Path, name: str) -> Path | None:
        target = owner.parent / name.strip().strip('"')
        if target.is_file():
            found.append(target)
            return target
        missing.append((owner, name.strip()))
        return None

    suffix = path.suffix.lower()
    if suffix == ".obj":
        for mtl_name in _obj_statements(path, ("mtllib",)):
            mtl = add(path, mtl_name)
            if mtl is not None:
                for image in _obj_statements(mtl, _MTL_MAPS):
                    add(mtl, image)
    elif suffix == ".gltf":
        try:
            info = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            info = {}
        for key in ("buffers", "images"):
            for item in info.get(key, []) if isinstance(info, dict) else []:
                uri = item.get("uri") if isinstance(item, dict) else None
                if isinstance(uri, str) and not uri.startswith("data:"):
                    add(path, urllib.parse.unquote(uri))
    return MeshFiles(found=found, missing=missing)


#: MTL statements that name an image: the file name is the last word (options come first)
_MTL_MAPS = ("map_ka", "map_kd", "map_ks", "map_ns", "map_d", "map_bump", "bump", "disp",
             "decal", "norm", "map_pr", "map_pm", "map_ke")


def _obj_statements(path: Path, keywords: tuple[str, ...]) -> list[str]:
    """The file names given by the statements ``keywords`` (lower case) of an OBJ or MTL file:
    all words after ``mtllib``, the last word after a map statement."""
    names = []
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return names
    for line in lines:
        words = line.split()
        if len(words) < 2 or words[0].lower() not in keywords:
            continue
        if words[0].lower() == "mtllib":
            names.extend(words[1:])
        else:
            names.append(words[-1])
    return names


def _scene_meshes(loaded: Any) -> list[trimesh.Trimesh]:
    """Triangle meshes of a loaded trimesh object, with scene transforms applied."""
    if isinstance(loaded, trimesh.Trimesh):
        return [loaded]
    if not isinstance(loaded, trimesh.Scene):
        return []
    meshes = []
    for node in loaded.graph.nodes_geometry:
        transform, geometry_name = loaded.graph[node]
        geometry = loaded.geometry.get(geometry_name)
        if isinstance(geometry, trimesh.Trimesh):
            mesh = geometry.copy()
            mesh.apply_transform(transform)
            meshes.append(mesh)
    return meshes


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:200] if text else "no details"


# --------------------------------------------------------------------------------------------
# normalising


def normalise(
    mesh: trimesh.Trimesh, settings: SceneSettings, path: Path | None = None
) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """Rotate the up axis to +Z, scale to metres, centre in x, y and rest on z = 0.

    Returns (world mesh, transform (4, 4) source -> world, scale in metres per source unit).
    """
    rotation = _UP_ROTATIONS[settings.up]
    rotated = np.asarray(mesh.vertices, dtype=np.float64) @ rotation.T
    if settings.scale is not None:
        scale = float(settings.scale)
    elif settings.height is not None:
        z_extent = float(np.ptp(rotated[:, 2]))
        if not z_extent > 0:
            raise InputError(
                "cannot rescale to a height: the mesh is flat in the up direction", path
            )
        scale = float(settings.height) / z_extent
    else:
        scale = 1.0
    scaled = rotated * scale
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    if settings.keep_position:
        if np.all(scaled[:, 2] < 0):
            raise InputError(
                "the whole target lies below the ground (z < 0 after the units and "
                "up axis); drop keep_position or move it",
                path,
            )
    else:
        lo, hi = scaled.min(axis=0), scaled.max(axis=0)
        transform[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    world = mesh.copy()
    world.apply_transform(transform)
    extent = float(np.max(np.ptp(world.vertices, axis=0)))
    if extent > 1e4:
        log.warning(
            "%s: the target is %.3g m across; are the units right? (try --scale)", path, extent
        )
    elif extent < 1e-2:
        log.warning(
            "%s: the target is only %.3g m across; are the units right? (try --scale)", path, extent
        )
    return world, transform, scale


# --------------------------------------------------------------------------------------------
# repairing


@dataclass
class Repaired:
    """A repaired, geometry-only mesh and how its faces relate to the input's.

    face_index (F,): input face of each face; flipped (F,): whether its winding was reversed.
    """

    mesh: trimesh.Trimesh
    repairs: list[str]
    face_index: np.ndarray
    flipped: np.ndarray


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


def _drop_faces(repaired: Repaired, drop: np.ndarray) -> Repaired:
    """The repaired mesh without the faces in ``drop`` (F,) bool; the face index follows."""
    if not drop.any():
        return repaired
    mesh = repaired.mesh.copy()
    mesh.update_faces(~drop)
    mesh.remove_unreferenced_vertices()
    return Repaired(mesh=mesh, repairs=repaired.repairs, face_index=repaired.face_index[~drop],
                    flipped=repaired.flipped[~drop])


# --------------------------------------------------------------------------------------------
# patches


def direct_surface(surface: trimesh.Trimesh, n_target: int
                   ) -> tuple[trimesh.Trimesh, list[str], dict[str, float | int]]:
    """The surface to remesh directly into ``n_target`` patches, why it is not clean (empty
    when it is), and what was left out of it.

    Parts smaller than one patch (area / n_target) cannot hold a patch and are left out, unless
    they add up to more than MAX_SMALL_PART_SHARE of the area; the surface is not clean with
    non-manifold edges, with more than MAX_CLEAN_PARTS parts of a patch or more, or with that
    much area in small parts."""
    faces = np.asarray(surface.faces)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    reasons = []
    if (uses > 2).any():
        reasons.append(f"{int(np.count_nonzero(uses > 2))} non-manifold edges")
    labels = trimesh.graph.connected_component_labels(surface.face_adjacency, len(faces))
    part_area = np.bincount(labels, weights=surface.area_faces)
    small = part_area < part_area.sum() / n_target
    if np.count_nonzero(~small) > MAX_CLEAN_PARTS:
        reasons.append(f"{np.count_nonzero(~small)} separate parts")
    small_share = float(part_area[small].sum() / part_area.sum())
    if small_share > MAX_SMALL_PART_SHARE:
        reasons.append(f"{np.count_nonzero(small)} parts smaller than a patch "
                       f"({100 * small_share:.2g} % of the area)")
    left_out = small[labels]
    record = {"small_parts_left_out": int(np.count_nonzero(small)),
              "small_parts_faces": int(np.count_nonzero(left_out)),
              "small_parts_area_m2": float(part_area[small].sum())}
    if reasons or not left_out.any():
        return surface, reasons, record
    kept = surface.copy()
    kept.update_faces(~left_out)
    kept.remove_unreferenced_vertices()
    log.info("left out %d parts smaller than a patch (%d faces, %.3g m^2)",
             record["small_parts_left_out"], record["small_parts_faces"],
             record["small_parts_area_m2"])
    return kept, reasons, record


def make_patches(target: trimesh.Trimesh, ground: np.ndarray, hidden: np.ndarray,
                 n_target: int) -> tuple[remesh.RemeshResult, dict[str, Any]]:
    """About ``n_target`` patches of the visible surface of ``target`` (world frame, repaired):
    its faces less the ``ground`` (F,) and ``hidden`` (F,) ones.

    A clean surface (direct_surface: no reason) is remeshed directly, hidden faces included so
    that their edges crowd no small triangles, and the patches nearest a hidden face dropped;
    when it is not clean, or the direct patches miss the targets of
    remesh.quality_shortfalls (beyond up to DIRECT_SLIVER_LIMIT of slivers), the patches are
    made from a closed proxy of the outer surface
    (exterior.outer_proxy, PROXY_OFFSET patch edges off it) instead, its ground cap dropped.
    Returns the patches and a record: path ("direct" | "proxy"), why, the proxy's grid, and
    the patches' distance to the visible target (median, p90, mean, max; m).
    """
    visible = target.copy()
    visible.update_faces(~hidden)
    surface = target.copy()
    surface.update_faces(~ground)
    surface.remove_unreferenced_vertices()
    direct, reasons, left_out = direct_surface(surface, n_target)
    if not reasons:
        hidden_faces = hidden[~ground]
        try:
            result = _remesh_dropping(direct, n_target, remesh.COUNT_TOLERANCE,
                                      lambda r: _nearest_hidden(r, surface, hidden_faces))
        except ValueError as exc:
            reasons = [f"the direct remesh failed ({_one_line(exc)})"]
        else:
            misses = remesh.quality_shortfalls(len(result.faces), n_target, result.quality)
            # slivers where a clean surface has details thinner than a patch are kept up to
            # a limit: a proxy would lift every patch half a patch edge off the surface
            others = remesh.quality_shortfalls(len(result.faces), n_target,
                                               {**result.quality, "sliver_share": 0.0})
            if not misses or (not others
                              and result.quality["sliver_share"] <= DIRECT_SLIVER_LIMIT):
                return result, {
                    "path": "direct",
                    **left_out,
                    "distance_to_target_m": remesh.surface_distance(result.mesh(), visible),
                }
            reasons = [f"the direct remesh gave {'; '.join(misses)}"]
    log.info("patches from a closed proxy of the outer surface: %s", "; ".join(reasons))
    length = remesh.target_edge_length(float(surface.area_faces[~hidden[~ground]].sum()),
                                       n_target)
    try:
        proxy = exterior.outer_proxy(visible, PROXY_OFFSET * length, PROXY_SPACING * length)
        # the proxy's area, not the input's (which counts covered and doubled faces), sets the
        # patch edge: an edge off by more than a tenth is worth a second pass
        proxy_length = remesh.target_edge_length(float(proxy.mesh().area), n_target)
        if abs(proxy_length - length) > 0.1 * length:
            proxy = exterior.outer_proxy(visible, PROXY_OFFSET * proxy_length,
                                         PROXY_SPACING * proxy_length)
    except ValueError as exc:
        raise InputError(f"no outer surface to cover ({_one_line(exc)})") from exc
    cap_height = 0.05 * proxy.spacing_m
    try:
        result = _remesh_dropping(proxy.mesh(), n_target, PROXY_COUNT_TOLERANCE,
                                  lambda r: exterior.ground_cap(r.vertices, r.faces, cap_height))
    except ValueError:
        result = None
    if result is None or len(result.faces) == 0:
        raise InputError(f"no patches can be made of the surface at {n_target} patches (it is "
                         "too thin or too small; try more patches)")
    return result, {
        "path": "proxy",
        "why": reasons,
        "proxy": {"spacing_m": proxy.spacing_m, "offset_m": proxy.offset_m,
                  "n_faces": int(len(proxy.faces))},
        "distance_to_target_m": remesh.surface_distance(result.mesh(), visible),
    }


def _remesh_dropping(mesh: trimesh.Trimesh, n_target: int, tolerance: float,
                     drop: Callable[[remesh.RemeshResult], np.ndarray]) -> remesh.RemeshResult:
    """remesh_patches of ``mesh`` less the faces ``drop`` marks (F,) bool, with the request
    corrected (at most twice) until ``n_target`` faces are left within ``tolerance``: what is
    dropped is known only after remeshing."""
    request = n_target
    for _ in range(3):
        whole = remesh.remesh_patches(mesh, request, tolerance=tolerance)
        mask = drop(whole)
        result = remesh.drop_faces(whole, mask) if mask.any() else whole
        if abs(len(result.faces) - n_target) <= tolerance * n_target:
            break
        request = max(4, round(request * n_target / max(len(result.faces), 1)))
    return result


def _nearest_hidden(result: remesh.RemeshResult, surface: trimesh.Trimesh,
                    hidden: np.ndarray) -> np.ndarray:
    """Patches (F,) of ``result`` whose centroid is nearest a ``hidden`` (S,) face of
    ``surface``."""
    if not hidden.any():
        return np.zeros(len(result.faces), dtype=bool)
    centroids = result.vertices[result.faces].mean(axis=1)
    _, _, nearest = trimesh.proximity.closest_point(surface, centroids)
    return hidden[nearest]


def ground_faces(mesh: trimesh.Trimesh, diagonal: float) -> np.ndarray:
    """Mask (F,) of faces that face down (n_z < -0.9) and lie on z = 0 (within 1e-3 diagonal)."""
    tolerance = GROUND_TOLERANCE * diagonal
    normals = mesh.face_normals
    on_ground = np.all(np.abs(mesh.vertices[mesh.faces][:, :, 2]) <= tolerance, axis=1)
    return (normals[:, 2] < GROUND_NORMAL_Z) & on_ground


# --------------------------------------------------------------------------------------------
# the stage


def build_scene(
    mesh_path: Path, out_dir: Path, settings: SceneSettings, name: str | None = None
) -> Path:
    """Load, normalise, repair, split into patches and texture a mesh file; returns
    out_dir/scene.json.

    Skipped (returns at once) when out_dir/scene.json exists with the same input hash
    (the mesh file's bytes and the settings).
    """
    mesh_path = Path(mesh_path)
    out_dir = Path(out_dir)
    settings.validate(mesh_path)
    json_path = out_dir / "scene.json"
    if not mesh_path.is_file():
        load_mesh(mesh_path)  # raises the specific InputError
    references = referenced_files(mesh_path)
    missing = [name for _, name in references.missing]
    input_hash = settings_hash(mesh_path, *references.found, missing,
                               dataclasses.asdict(settings), SCENE_ALGORITHM_VERSION)
    if current_record(json_path, SCENE_SCHEMA, input_hash) is not None:
        log.info("scene %s is up to date (input hash %s); skipped", out_dir, input_hash)
        return json_path

    for owner, name in references.missing:
        log.warning("%s: the file %s it refers to is missing; a procedural texture is used "
                    "instead", owner, name)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded = load_mesh(mesh_path)
    world, transform, scale = normalise(loaded, settings, mesh_path)
    timings["load_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    repaired = repair(world)
    if len(repaired.mesh.faces) == 0:
        raise InputError("no faces are left after removing degenerate ones", mesh_path)
    bounds = np.array([repaired.mesh.vertices.min(axis=0), repaired.mesh.vertices.max(axis=0)])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    ground = ground_faces(repaired.mesh, diagonal)
    if ground.all() or not repaired.mesh.area_faces[~ground].sum() > 0:
        raise InputError(
            "nothing is left to cover: every face lies face-down on the ground", mesh_path
        )
    timings["repair_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    patch_edge = remesh.target_edge_length(float(repaired.mesh.area_faces[~ground].sum()),
                                           settings.patches)
    hidden = exterior.hidden_faces(repaired.mesh, candidates=~ground, spacing_m=patch_edge)
    hidden_record = hidden.summary(repaired.mesh.area_faces)
    if hidden.hidden[~ground].all():
        raise InputError(
            "every face is enclosed or below the ground: nothing on the target can be seen "
            "from outside", mesh_path)
    if hidden_record["n_faces"]:
        log.info(
            "dropped %d faces (%.4g m^2) that no outside camera can see: %d enclosed (inside "
            "another part or a sealed cavity), %d below the ground", hidden_record["n_faces"],
            hidden_record["area_m2"], hidden_record["enclosed_faces"],
            hidden_record["below_ground_faces"])
    timings["hidden_s"] = time.perf_counter() - t0
    visible = _drop_faces(repaired, hidden.hidden)
    target = visible.mesh
    ground_all, ground = ground, ground[~hidden.hidden]
    if ground.any():
        log.info("%d ground-contact faces are not part of the surface to cover",
                 int(np.count_nonzero(ground)))

    t0 = time.perf_counter()
    try:
        result, patch_record = make_patches(repaired.mesh, ground_all, hidden.hidden,
                                            settings.patches)
    except InputError as exc:
        raise InputError(exc.problem, mesh_path) from exc
    patches = result.mesh()
    timings["remesh_s"] = time.perf_counter() - t0
    n = len(patches.faces)
    log.info(
        "%d patches (target %d, %s path) in %d passes, L = %.4g m, area CV %.3f, "
        "mean min angle %.1f deg",
        n,
        settings.patches,
        patch_record["path"],
        result.passes,
        result.edge_length,
        result.quality["area_cv"],
        result.quality["mean_min_angle_deg"],
    )
    misses = remesh.quality_shortfalls(n, settings.patches, result.quality)
    if misses:
        log.warning("the patches miss their targets: %s", "; ".join(misses))

    t0 = time.perf_counter()
    render, render_note = _render_mesh(world, visible, result.edge_length, settings, diagonal)
    timings["texture_s"] = time.perf_counter() - t0

    out_dir.mkdir(parents=True, exist_ok=True)
    write_bytes(out_dir / "target.ply", _ply_bytes(target))
    write_bytes(out_dir / "patches.ply", _ply_bytes(patches))
    write_bytes(out_dir / "texture.png", texture.png_bytes(render.image))
    write_bytes(out_dir / "render.mtl", texture.mtl_bytes("texture.png"))
    write_bytes(out_dir / "render.obj", texture.obj_bytes(render, "render.mtl"))
    preview = None
    try:
        write_bytes(out_dir / "preview.png", texture.png_bytes(_preview(patches)))
        preview = "preview.png"
    except Exception as exc:  # a preview is a nicety, never a reason to fail
        log.warning("no preview: %s", _one_line(exc))

    info: dict[str, Any] = {
        "schema": SCENE_SCHEMA,
        "name": name or mesh_path.stem,
        "source": relative_path(mesh_path, out_dir),
        "source_files": [relative_path(p, out_dir) for p in references.found],
        "missing_files": missing,
        "input_hash": input_hash,
        "settings": dataclasses.asdict(settings),
        "transform": transform,
        "up": settings.up,
        "scale": scale,
        "repairs": repaired.repairs,
        "repaired_faces": int(len(repaired.mesh.faces)),
        "bounds": bounds,
        "diagonal_m": diagonal,
        "target": {
            "mesh": "target.ply",
            "n_faces": len(target.faces),
            "area_m2": float(target.area),
            "watertight": bool(target.is_watertight),
        },
        "patches": {
            "mesh": "patches.ply",
            "n_patches": n,
            "requested": settings.patches,
            "edge_length_m": result.edge_length,
            "area_m2": float(patches.area),
            **result.quality,
            "meets_targets": not misses,
            "shortfalls": misses,
            **patch_record,
            "ground_faces_removed": int(np.count_nonzero(ground)),
            "remesh_passes": result.passes,
            "decimated_from": result.decimated_from,
        },
        "hidden": {
            "definition": exterior.HIDDEN_DEFINITION,
            **hidden_record,
        },
        "render": {
            "mesh": "render.obj",
            "mtl": "render.mtl",
            "texture": "texture.png",
            "texture_source": render.source,
            "n_faces": render.n_faces,
            **render_note,
        },
        "preview": preview,
        "timings_s": timings,
    }
    names = ["target.ply", "patches.ply", "render.obj", "render.mtl", "texture.png"]
    info["outputs"] = output_digests(out_dir, [out_dir / n for n in names + [preview] if n])
    write_json(json_path, info)
    return json_path


def _ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary PLY of the vertices and faces only (face order kept)."""
    plain = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return trimesh.exchange.ply.export_ply(plain, encoding="binary", include_attributes=False)


def _render_mesh(
    world: trimesh.Trimesh,
    repaired: Repaired,
    edge_length: float,
    settings: SceneSettings,
    diagonal: float,
) -> tuple[texture.RenderMesh, dict[str, Any]]:
    """The render mesh: the input's own UVs and texture (on the repaired faces: same faces and
    windings as the target), or the target with a procedural atlas."""
    own = texture.own_texture(world)
    target = repaired.mesh
    if own is not None:
        uv, image = own
        log.info("keeping the mesh's own texture (%dx%d)", image.shape[1], image.shape[0])
        faces = np.asarray(world.faces, dtype=np.int64)[repaired.face_index]
        faces[repaired.flipped] = faces[repaired.flipped][:, ::-1]
        render = texture.RenderMesh(
            vertices=np.asarray(world.vertices, dtype=np.float64),
            faces=faces,
            uv=uv,
            image=image,
            source="own",
        )
        return render, {}
    vertices = np.asarray(target.vertices, dtype=np.float64)
    faces = np.asarray(target.faces, dtype=np.int64)
    # the atlas keeps its size: more texels per face than the images resolve would alias
    # (TinyRenderer samples the nearest texel), so a larger mesh is decimated for rendering
    size = settings.texture_size
    note: dict[str, Any] = {"atlas_size": size}
    cap = texture.max_atlas_faces(size)
    if len(faces) > cap:
        vertices, faces = remesh.decimate_to(vertices, faces, int(cap * 0.9))
        note["decimated_from"] = int(len(target.faces))
        log.info(
            "render mesh decimated from %d to %d faces to fit the %d^2 texture atlas",
            len(target.faces),
            len(faces),
            size,
        )
    render = texture.procedural_render_mesh(
        vertices, faces, edge_length, size, diagonal, settings.texture_seed
    )
    return render, note


def _preview(patches: trimesh.Trimesh, size: int = 480) -> np.ndarray:
    """An orthographic, shaded view (size, size, 3) uint8 of the patches from the front-left,
    above; each patch in a shade of its own so the triangulation shows."""
    direction = np.array([1.0, -1.5, -0.8])  # viewing direction, towards the target
    direction /= np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(direction, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, direction)
    centre = patches.bounds.mean(axis=0)
    radius = float(np.linalg.norm(np.ptp(patches.bounds, axis=0))) / 2 * 1.05
    s = (np.arange(size) + 0.5) / size * 2 - 1
    gx, gy = np.meshgrid(s, -s)
    origins = (
        centre
        - direction * radius * 3
        + gx.reshape(-1, 1) * radius * right
        + gy.reshape(-1, 1) * radius * true_up
    )
    rays = np.tile(direction, (len(origins), 1))
    index_tri, index_ray = patches.ray.intersects_id(origins, rays, multiple_hits=False)[:2]
    image = np.full((size * size, 3), 255, dtype=np.uint8)
    normals = patches.face_normals[index_tri]
    light = np.array([0.3, -0.5, 1.0]) / math.sqrt(0.3**2 + 0.5**2 + 1.0)
    shade = 0.35 + 0.55 * np.abs(normals @ light)
    jitter = 0.9 + 0.1 * ((index_tri * 2654435761) % 997) / 997.0
    value = np.clip(shade * jitter, 0, 1)
    base = np.array([0.55, 0.7, 0.9])
    image[index_ray] = (value[:, None] * base[None, :] * 255).astype(np.uint8)
    return image.reshape(size, size, 3)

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
import logging
import math
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import csgraph

from vpsim import artifacts, remesh, texture
from vpsim.artifacts import (
    current_record,
    read_record,
    relative_path,
    settings_hash,
    write_bytes,
    write_json,
)
from vpsim.errors import InputError
from vpsim.settings import SceneSettings

log = logging.getLogger(__name__)

SCENE_SCHEMA = artifacts.SCENE_SCHEMA
SCENE_ALGORITHM_VERSION = 2  # bump when the scene stage's output for the same inputs changes
GROUND_NORMAL_Z = -0.9  # faces with n_z below this ...
GROUND_TOLERANCE = 1e-3  # ... and all vertices within this fraction of the diagonal of z = 0
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")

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

    def path(self, key: str) -> Path:
        """Path of a mesh named in scene.json: "target", "patches" or "render"."""
        return self.directory / self.info[key]["mesh"]


def load_scene(path: Path) -> Scene:
    """Load a scene folder (or its scene.json); the patch order of patches.ply is kept."""
    path = Path(path)
    json_path = path / "scene.json" if path.is_dir() else path
    info = read_record(json_path, SCENE_SCHEMA, missing="no scene.json (run the scene stage first)")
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
    """Pairs (P,), (P,) of faces sharing an edge, and whether each pair is wound consistently."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    forward = edges[:, 0] < edges[:, 1]
    key = np.sort(edges, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner, forward = key[order], owner[order], forward[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    i = np.flatnonzero(same)
    # consistent neighbours traverse their shared edge in opposite directions
    return owner[i], owner[i + 1], forward[i] != forward[i + 1]


def fix_winding(mesh: trimesh.Trimesh) -> np.ndarray:
    """Make the winding consistent within each connected component; returns the mask (F,) of
    faces flipped.

    Spanning-tree propagation over edge-adjacent faces (fast; trimesh's version is slow for large
    meshes). In each component, the smaller (by area) set of faces is flipped.
    """
    faces = np.asarray(mesh.faces)
    a, b, consistent = _face_pairs(faces)
    n = len(faces)
    if consistent.all():
        return np.zeros(n, dtype=bool)
    graph = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    parity_of_pair = sparse.coo_matrix(
        ((~consistent).astype(np.int8) + 1, (a, b)), shape=(n, n)
    ).tocsr()
    parity_of_pair = parity_of_pair.maximum(parity_of_pair.T)
    graph = graph + graph.T
    n_comp, labels = csgraph.connected_components(graph, directed=False)
    flip = np.zeros(n, dtype=bool)
    areas = mesh.area_faces
    for comp in range(n_comp):
        members = np.flatnonzero(labels == comp)
        if len(members) < 2:
            continue
        order, pred = csgraph.breadth_first_order(
            graph, members[0], directed=False, return_predecessors=True
        )
        p_of = np.asarray(parity_of_pair[pred[order[1:]], order[1:]]).ravel() == 2
        for node, parent, odd in zip(
            order[1:].tolist(), pred[order[1:]].tolist(), p_of.tolist(), strict=True
        ):
            flip[node] = flip[parent] ^ odd
        if areas[members[flip[members]]].sum() > areas[members].sum() / 2:
            flip[members] = ~flip[members]
    if flip.any():
        new = faces.copy()
        new[flip] = new[flip][:, ::-1]
        mesh.faces = new
    return flip


def fix_outward(mesh: trimesh.Trimesh) -> np.ndarray:
    """Point normals outward; returns the mask (F,) of faces inverted.

    Closed (watertight) components with negative volume are inverted; an open surface is
    inverted when its area-weighted normals point towards its centroid on average.
    """
    faces = np.asarray(mesh.faces).copy()
    flip = np.zeros(len(faces), dtype=bool)
    tri = mesh.triangles
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * normal
    components = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1
    )
    vertices = np.asarray(mesh.vertices)
    centroid = vertices[np.unique(faces)].mean(axis=0)
    open_parts = []
    for members in components:
        members = np.asarray(members)
        sub = trimesh.Trimesh(vertices, faces[members], process=False)
        if sub.is_watertight:
            # signed volume by the divergence theorem
            t = tri[members]
            volume = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
            if volume < 0:
                flip[members] = True
        else:
            open_parts.append(members)
    if open_parts:
        members = np.concatenate(open_parts)
        outward = np.einsum("ij,ij->", cross[members], tri[members].mean(axis=1) - centroid)
        if outward < 0:
            flip[members] = True
    if flip.any():
        faces[flip] = faces[flip][:, ::-1]
        mesh.faces = faces
    return flip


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
    input_hash = settings_hash(mesh_path, dataclasses.asdict(settings), SCENE_ALGORITHM_VERSION)
    if _up_to_date(json_path, input_hash):
        log.info("scene %s is up to date (input hash %s); skipped", out_dir, input_hash)
        return json_path

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded = load_mesh(mesh_path)
    world, transform, scale = normalise(loaded, settings, mesh_path)
    timings["load_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    repaired = repair(world)
    target, repairs = repaired.mesh, repaired.repairs
    if len(target.faces) == 0:
        raise InputError("no faces are left after removing degenerate ones", mesh_path)
    bounds = np.array([target.vertices.min(axis=0), target.vertices.max(axis=0)])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    ground = ground_faces(target, diagonal)
    surface = target.copy()
    if ground.any():
        surface.update_faces(~ground)
        surface.remove_unreferenced_vertices()
        log.info(
            "removed %d ground-contact faces from the surface to cover",
            int(np.count_nonzero(ground)),
        )
    if len(surface.faces) == 0 or not surface.area > 0:
        raise InputError(
            "nothing is left to cover: every face lies face-down on the ground", mesh_path
        )
    timings["repair_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = remesh.remesh_patches(surface, settings.patches)
    patches = result.mesh()
    hausdorff, distance_mean = remesh.surface_distance(patches, target)
    timings["remesh_s"] = time.perf_counter() - t0
    n = len(patches.faces)
    log.info(
        "%d patches (target %d) in %d passes, L = %.4g m, area CV %.3f, min angle %.1f deg",
        n,
        settings.patches,
        result.passes,
        result.edge_length,
        result.quality["area_cv"],
        result.quality["min_angle_deg"],
    )
    if abs(n - settings.patches) > 0.1 * settings.patches:
        log.warning("%d patches instead of the requested %d", n, settings.patches)

    t0 = time.perf_counter()
    render, render_note = _render_mesh(world, repaired, result.edge_length, settings, diagonal)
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
        "input_hash": input_hash,
        "settings": dataclasses.asdict(settings),
        "transform": transform,
        "up": settings.up,
        "scale": scale,
        "repairs": repairs,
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
            "hausdorff_m": hausdorff,
            "distance_mean_m": distance_mean,
            "ground_faces_removed": int(np.count_nonzero(ground)),
            "remesh_passes": result.passes,
            "decimated_from": result.decimated_from,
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
    write_json(json_path, info)
    return json_path


def _up_to_date(json_path: Path, input_hash: str) -> bool:
    info = current_record(json_path, SCENE_SCHEMA, input_hash)
    try:
        names = [info["target"]["mesh"], info["patches"]["mesh"], info["render"]["mesh"],
                 info["render"]["mtl"], info["render"]["texture"]]
    except (KeyError, TypeError):
        return False
    return all((json_path.parent / n).is_file() for n in names)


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
    note: dict[str, Any] = {}
    cap = texture.max_atlas_faces(settings.texture_size)
    if len(faces) > cap:
        vertices, faces = remesh.decimate(vertices, faces, int(cap * 0.9))
        note["decimated_from"] = int(len(target.faces))
        log.info(
            "render mesh decimated from %d to %d faces to fit the %d^2 texture atlas",
            len(target.faces),
            len(faces),
            settings.texture_size,
        )
    render = texture.procedural_render_mesh(
        vertices, faces, edge_length, settings.texture_size, diagonal, settings.texture_seed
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

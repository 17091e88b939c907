"""Loading a mesh file: the formats (OBJ, PLY, STL, OFF, glTF/GLB), the files it refers to
(material libraries, buffers, images) and its normalisation into the world frame (units, up axis).

World frame: right-handed, metres, Z up, the target resting on z = 0 and centred in x and y (the
bounding-box centre), unless ``keep_position``. Up-axis rotations (source -> world), all proper
(right-handed) rotations:

- ``up = "z"``: identity.
- ``up = "y"``: +90 deg about X: source +Y -> world +Z, source +Z -> world -Y, +X stays +X.
- ``up = "x"``: -90 deg about Y: source +X -> world +Z, source +Z -> world -X, +Y stays +Y.
"""

from __future__ import annotations

import json
import logging
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from vpsim.core.errors import InputError
from vpsim.core.settings import SceneSettings

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")

_UP_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
}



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
            f"not a readable mesh ({type(exc).__name__}: {one_line(exc)})", path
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


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line, at most 200 characters."""
    text = " ".join(str(exc).split())
    return text[:200] if text else "no details"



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

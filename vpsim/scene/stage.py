"""The scene stage: load a mesh file and normalise it into the world frame
(:mod:`vpsim.scene.loading`), repair it (:mod:`vpsim.scene.repair`), drop the faces no camera
can see (:mod:`vpsim.scene.exterior`), split it into patches (:mod:`vpsim.scene.patches`) and
texture it for rendering (:mod:`vpsim.scene.texture`); and load a built scene folder back.

Output folder: target.ply, patches.ply (face i is patch i), render.obj + render.mtl + texture.png,
preview.png, scene.json (see ``build_scene``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from vpsim.core import artifacts
from vpsim.core.artifacts import (
    output_digests,
    relative_path,
    settings_hash,
    write_bytes,
)
from vpsim.core.errors import InputError
from vpsim.core.records import SceneRecord
from vpsim.core.settings import SceneSettings
from vpsim.core.timing import StepTimes
from vpsim.scene import exterior, remesh, texture
from vpsim.scene.loading import load_mesh, normalise, one_line, referenced_files
from vpsim.scene.materials import Material
from vpsim.scene.patches import make_patches
from vpsim.scene.repair import Repaired, repair

log = logging.getLogger(__name__)

SCENE_SCHEMA = artifacts.SCENE_SCHEMA
SCENE_ALGORITHM_VERSION = 3  # bump when the scene stage's output for the same inputs changes


@dataclass
class Scene:
    """A built scene folder, loaded.

    target: the ground-truth surface (world frame, repaired, ground-contact faces included);
    patches: face i is patch i (world frame, ground-contact faces excluded).
    """

    directory: Path
    record: SceneRecord
    target: trimesh.Trimesh
    patches: trimesh.Trimesh

    @cached_property
    def patch_corners(self) -> np.ndarray:
        """(N, 3, 3) float64 corners (m) of each patch, in the winding order of the face."""
        return np.asarray(self.patches.vertices, dtype=np.float64)[self.patches.faces]

    @cached_property
    def patch_centroids(self) -> np.ndarray:
        """(N, 3) float64 centroids (m)."""
        return triangle_frames(self.patch_corners)[0]

    @property
    def n_patches(self) -> int:
        return int(len(self.patches.faces))

    @property
    def surface_summary(self) -> dict[str, Any]:
        """What scene.json says about the surface to cover, for plan.json and the report: how
        the patches were made ("direct" | "proxy"), their distance to the target (m: median,
        p90, max) and the faces dropped as never visible from outside (count, area in m^2, by
        reason)."""
        patches, hidden = self.record.patches, self.record.hidden
        distance = patches.get("distance_to_target_m") or {}
        return {
            "path": patches.get("path", "direct"),
            "distance_to_target_m": {k: distance.get(k) for k in ("median", "p90", "max")},
            "hidden_faces": hidden.get("n_faces", 0),
            "hidden_area_m2": hidden.get("area_m2", 0.0),
            "hidden_enclosed_faces": hidden.get("enclosed_faces", 0),
            "hidden_below_ground_faces": hidden.get("below_ground_faces", 0),
            "target_faces": self.record.repaired_faces,
        }

    def path(self, key: str) -> Path:
        """Path of a mesh named in scene.json: "target", "patches" or "render"."""
        return self.directory / getattr(self.record, key)["mesh"]


def triangle_frames(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (N, 3) and unit normals (N, 3) (right-hand rule; zero for a degenerate
    triangle) of triangles given by their corners (N, 3, 3), float64."""
    corners = np.asarray(corners, dtype=np.float64)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return corners.mean(axis=1), normals / np.where(length > 0, length, 1.0)


def load_scene(path: Path) -> Scene:
    """Load a scene folder (or its scene.json); the patch order of patches.ply is kept."""
    record = SceneRecord.read(path, missing="no scene.json (run the scene stage first)")
    record.check_outputs()
    directory = record.path.parent
    meshes = []
    for key in ("target", "patches"):
        mesh_path = directory / str(getattr(record, key).get("mesh"))
        if not mesh_path.is_file():
            raise InputError(f"the scene's {key} mesh is missing", mesh_path)
        meshes.append(trimesh.load(mesh_path, process=False, force="mesh"))
    return Scene(directory=directory, record=record, target=meshes[0], patches=meshes[1])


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
    if SceneRecord.current(json_path, input_hash, "scene") is not None:
        return json_path

    for owner, missing_name in references.missing:
        log.warning("%s: the file %s it refers to is missing; a procedural texture is used "
                    "instead", owner, missing_name)
    times = StepTimes()
    with times.step("load"):
        loaded = load_mesh(mesh_path)
        world, transform, scale = normalise(loaded, settings, mesh_path)
    with times.step("repair"):
        repaired, bounds, diagonal, ground = _repaired(world, mesh_path)
    with times.step("hidden"):
        hidden, hidden_record = _hidden(repaired, ground, settings.patches, mesh_path)
    visible = repaired.without_faces(hidden.hidden)
    target = visible.mesh
    ground_all, ground = ground, ground[~hidden.hidden]
    if ground.any():
        log.info("%d ground-contact faces are not part of the surface to cover",
                 int(np.count_nonzero(ground)))

    with times.step("remesh"):
        try:
            result, patch_record = make_patches(repaired.mesh, ground_all, hidden.hidden,
                                                settings.patches)
        except InputError as exc:
            raise InputError(exc.problem, mesh_path) from exc
        patches = result.mesh()
    n = len(patches.faces)
    misses = _patch_shortfalls(result, patch_record, settings.patches)

    with times.step("texture"):
        render, render_note = _render_mesh(world, visible, result.edge_length, settings,
                                           diagonal)
    with times.step("write"):
        preview = _write_meshes(out_dir, target, patches, render)
    times.total()

    info: dict[str, Any] = {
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
        "timings_s": times.wall_s,
        "cpu_s": times.cpu_s,
    }
    names = ["target.ply", "patches.ply", "render.obj", "render.mtl", "texture.png"]
    info["outputs"] = output_digests(out_dir, [out_dir / n for n in names + [preview] if n])
    return SceneRecord(**info).write(json_path)


def _repaired(world: trimesh.Trimesh, mesh_path: Path
              ) -> tuple[Repaired, np.ndarray, float, np.ndarray]:
    """The repaired ``world`` mesh, its bounds (2, 3) and diagonal (m) and its ground-contact
    faces (F,) bool; refuses a mesh with nothing left to cover."""
    repaired = repair(world)
    if len(repaired.mesh.faces) == 0:
        raise InputError("no faces are left after removing degenerate ones", mesh_path)
    bounds = np.array([repaired.mesh.vertices.min(axis=0), repaired.mesh.vertices.max(axis=0)])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    ground = exterior.ground_faces(repaired.mesh, diagonal)
    if ground.all() or not repaired.mesh.area_faces[~ground].sum() > 0:
        raise InputError(
            "nothing is left to cover: every face lies face-down on the ground", mesh_path
        )
    return repaired, bounds, diagonal, ground


def _hidden(repaired: Repaired, ground: np.ndarray, n_patches: int, mesh_path: Path
            ) -> tuple[exterior.HiddenFaces, dict[str, float | int]]:
    """The faces of the repaired mesh no outside camera can see (the ``ground`` (F,) faces are
    not tested), sampled at the edge of ``n_patches`` patches, and their summary; refuses a
    mesh of which nothing can be seen."""
    patch_edge = remesh.target_edge_length(float(repaired.mesh.area_faces[~ground].sum()),
                                           n_patches)
    hidden = exterior.hidden_faces(repaired.mesh, candidates=~ground, spacing_m=patch_edge)
    record = hidden.summary(repaired.mesh.area_faces)
    if hidden.hidden[~ground].all():
        raise InputError(
            "every face is enclosed or below the ground: nothing on the target can be seen "
            "from outside", mesh_path)
    if record["n_faces"]:
        log.info(
            "dropped %d faces (%.4g m^2) that no outside camera can see: %d enclosed (inside "
            "another part or a sealed cavity), %d below the ground", record["n_faces"],
            record["area_m2"], record["enclosed_faces"], record["below_ground_faces"])
    return hidden, record


def _patch_shortfalls(result: remesh.RemeshResult, record: dict[str, Any], requested: int
                      ) -> list[str]:
    """Log the patches made (``record``: make_patches's) and return the quality targets of
    remesh.quality_shortfalls they miss (logged as a warning)."""
    n = len(result.faces)
    log.info(
        "%d patches (target %d, %s path) in %d passes, L = %.4g m, area CV %.3f, "
        "mean min angle %.1f deg",
        n,
        requested,
        record["path"],
        result.passes,
        result.edge_length,
        result.quality["area_cv"],
        result.quality["mean_min_angle_deg"],
    )
    misses = remesh.quality_shortfalls(n, requested, result.quality)
    if misses:
        log.warning("the patches miss their targets: %s", "; ".join(misses))
    return misses


def _write_meshes(out_dir: Path, target: trimesh.Trimesh, patches: trimesh.Trimesh,
                  render: texture.RenderMesh) -> str | None:
    """Write the scene's meshes and texture into ``out_dir``, and the preview when it can be
    drawn; returns the preview's file name (None: no preview)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_bytes(out_dir / "target.ply", _ply_bytes(target))
    write_bytes(out_dir / "patches.ply", _ply_bytes(patches))
    write_bytes(out_dir / "texture.png", texture.png_bytes(render.image))
    write_bytes(out_dir / "render.mtl", texture.mtl_bytes("texture.png"))
    write_bytes(out_dir / "render.obj", texture.obj_bytes(render, "render.mtl"))
    try:
        write_bytes(out_dir / "preview.png", texture.png_bytes(_preview(patches)))
    except Exception as exc:  # a preview is a nicety, never a reason to fail
        log.warning("no preview: %s", one_line(exc))
        return None
    return "preview.png"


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
    material = Material(settings.texture_material, settings.texture_contrast,
                        settings.texture_feature_scale)
    render = texture.procedural_render_mesh(
        vertices, faces, edge_length, size, diagonal, settings.texture_seed, material=material
    )
    note["material"] = dataclasses.asdict(material)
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

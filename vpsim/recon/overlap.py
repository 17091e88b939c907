"""Which image pairs can overlap: the known target's surface patches each image sees from its
telemetry pose, and the pairs that share some (the pairs matching needs to try).

A patch counts as seen by an image when its centroid lies in front of the camera, projects
inside the image grown by ``margin`` of its size on every side (for the telemetry's pose
error), faces the camera and is not hidden by the rest of the surface (one ray cast per
image and patch). Matching only the pairs that share at least one seen patch skips the pairs
that cannot have a geometrically verified relation; scripts/profile_run.py and the tests
check that none that exhaustive matching verifies is lost.
"""

from __future__ import annotations

import logging

import numpy as np
import trimesh

from vpsim.core.errors import InputError
from vpsim.core.raycast import RayCaster
from vpsim.core.records import CapturesRecord, PlanRecord
from vpsim.recon.flight import Flight

log = logging.getLogger(__name__)

MARGIN = 0.1  # the image grown by this share of its width / height on every side
MIN_SHARED_PATCHES = 1  # seen patches a pair must share to be matched


def target_patches(flight: Flight) -> trimesh.Trimesh | None:
    """The patch mesh (one face a patch, world metres) of the scene the flight's plan was
    made on, through captures.json's "plan" and plan.json's "scene"; None (logged) when the
    flight does not name one that exists."""
    try:
        record = CapturesRecord.read(flight.path)
        if not record.plan:
            return None
        plan_path = (flight.path.parent / record.plan).resolve()
        plan = PlanRecord.read(plan_path)
        patches = plan.scene.patches if plan.scene is not None else None
        if not patches:
            return None
        mesh = trimesh.load((plan_path.parent / patches).resolve(), process=False,
                            force="mesh")
    except (InputError, OSError, ValueError) as exc:
        log.info("matching: no target surface to predict overlaps with (%s)", exc)
        return None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return None
    return mesh


def seen_patches(flight: Flight, patches: trimesh.Trimesh, margin: float = MARGIN
                 ) -> np.ndarray:
    """(I, P) bool: which of the P patches each of the flight's I images sees from its
    telemetry pose (see the module's docstring)."""
    triangles = np.asarray(patches.triangles, dtype=np.float64)
    centroids = triangles.mean(axis=1)
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    twice_area = np.linalg.norm(normals, axis=1)
    normals /= np.maximum(twice_area, 1e-12)[:, None]
    edge = float(np.sqrt(np.median(twice_area)))  # about a patch's edge length (m)
    caster = RayCaster(triangles)
    k = flight.camera
    w, h = k["width"], k["height"]
    lo = np.array([-margin * w - 0.5, -margin * h - 0.5])
    hi = np.array([(1 + margin) * w - 0.5, (1 + margin) * h - 0.5])
    seen = np.zeros((len(flight.images), len(centroids)), dtype=bool)
    for row, image in enumerate(flight.images):
        cam = centroids @ image.rotation.T + image.translation  # (P, 3) camera frame
        front = cam[:, 2] > 1e-9
        z = np.where(front, cam[:, 2], 1.0)
        uv = np.stack([k["fx"] * cam[:, 0] / z + k["cx"], k["fy"] * cam[:, 1] / z + k["cy"]],
                      axis=1)
        to_patch = centroids - image.position
        dist = np.linalg.norm(to_patch, axis=1)
        ok = (front & np.all((uv >= lo) & (uv <= hi), axis=1)
              & (np.einsum("pk,pk->p", normals, -to_patch) > 0))
        index = np.flatnonzero(ok)
        if len(index):
            hit, _ = caster.first_hit(np.repeat(image.position[None], len(index), axis=0),
                                      to_patch[index] / dist[index, None])
            seen[row, index[hit >= dist[index] - 0.05 * edge]] = True
    return seen


def overlap_pairs(seen: np.ndarray, min_shared: int = MIN_SHARED_PATCHES
                  ) -> list[tuple[int, int]]:
    """Pairs (i < j) of images that share at least ``min_shared`` seen patches; ``seen``:
    (I, P) bool from :func:`seen_patches`."""
    counts = seen.astype(np.int32) @ seen.T.astype(np.int32)  # (I, I) shared patches
    i, j = np.nonzero(np.triu(counts >= min_shared, k=1))
    return [(int(a), int(b)) for a, b in zip(i, j, strict=True)]


def predicted_pairs(flight: Flight) -> list[tuple[int, int]] | None:
    """The image pairs that can overlap (:func:`overlap_pairs` of :func:`seen_patches`), None
    when the flight's target surface is not known."""
    patches = target_patches(flight)
    if patches is None:
        return None
    return overlap_pairs(seen_patches(flight, patches))


"""The patches of a scene: about the requested number of well-shaped triangles over the
surface a camera outside can see, remeshed directly from a clean surface or from a closed proxy
of the outer surface (:func:`make_patches`; the remesher itself is :mod:`vpsim.scene.remesh`)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import trimesh

from vpsim.core.errors import InputError
from vpsim.scene import exterior, remesh
from vpsim.scene.loading import one_line

log = logging.getLogger(__name__)

MAX_CLEAN_PARTS = 8  # a surface of more separate parts (of a patch or more) is patched through
#                      a proxy, and so is one with more than this share of its area in parts
MAX_SMALL_PART_SHARE = 0.05  # smaller than a patch (fewer are left out of a direct remesh)
DIRECT_SLIVER_LIMIT = 0.05  # a clean surface's direct patches are kept with up to this share
#                             of slivers (details thinner than a patch) if all else is met
PROXY_OFFSET = 0.5  # the proxy lies this many patch edges off the surface: thinner walls or
#                     narrower gaps than a patch cannot be patched with well-shaped triangles
PROXY_SPACING = 0.25  # proxy grid spacing, in patch edge lengths
PROXY_COUNT_TOLERANCE = 0.04  # the proxy's remesh aims closer (its cap is dropped afterwards)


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
            reasons = [f"the direct remesh failed ({one_line(exc)})"]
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
        raise InputError(f"no outer surface to cover ({one_line(exc)})") from exc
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


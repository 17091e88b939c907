"""The sampling space of Algorithm 1 and uniform sampling of viewpoint positions inside it.

The solid target T is voxelised; D1 = T dilated by a Euclidean ball of radius FOD max, D2 = T
dilated by a ball of radius FOD min (both from one exact Euclidean distance transform), and the
sampling space is D1 - D2 above the minimum flying height. A mesh that is not closed can let
the voxel fill leak into its inside; then each connected piece of the space is judged by the
generalised winding number at voxels spread over it: dropped when inside, kept when outside,
and marked for an exact test per position where its voxels disagree (an open box's inside
joined to the outside through its opening). Positions are drawn uniformly in that voxel set
and then checked exactly against the mesh (distance to the surface at least FOD min, and there
outside by winding number; altitude) where the voxels are ambiguous.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from vpsim.core.errors import InputError
from vpsim.core.voxels import MAX_VOXELS, solid_voxels, winding_numbers

log = logging.getLogger(__name__)

PIECE_SAMPLES = 64  # voxels whose winding numbers judge a piece of space (open meshes)...
PIECE_BUDGET = 4096  # ... fewer (down to 4) when there are many pieces: samples in all


@dataclass(frozen=True)
class SamplingSpace:
    """Voxel sampling space: ``mask`` (X, Y, Z) bool over a grid of cubes of side ``pitch`` (m)
    whose voxel (0, 0, 0) has its lower corner at ``origin`` (3,); ``solid`` is the voxelised
    target and ``distance`` (X, Y, Z) float32 the Euclidean distance (m) from each voxel centre
    to the nearest solid voxel centre. ``ambiguous`` (X, Y, Z) bool (None: nowhere) marks the
    voxels where only an exact winding number tells inside from outside (open meshes)."""

    origin: np.ndarray
    pitch: float
    mask: np.ndarray
    solid: np.ndarray
    distance: np.ndarray
    fod_min_m: float
    fod_max_m: float
    min_altitude_m: float
    ambiguous: np.ndarray | None = None

    @functools.cached_property
    def voxels(self) -> np.ndarray:
        """Integer indices (V, 3) of the voxels in the sampling space."""
        return np.argwhere(self.mask)

    @property
    def volume_m3(self) -> float:
        return float(self.mask.sum()) * self.pitch**3


def voxel_centres(index: np.ndarray, origin: np.ndarray, pitch: float) -> np.ndarray:
    """Centres (..., 3) m of the voxels with integer indices (..., 3) of a grid whose voxel
    (0, 0, 0) has its lower corner at ``origin`` (3,) m, of ``pitch`` m."""
    return origin + (np.asarray(index) + 0.5) * pitch


def auto_pitch(bounds: np.ndarray, fod_min_m: float, fod_max_m: float) -> float:
    """A voxel size resolving the target and FOD min, capped so the grid stays <= MAX_VOXELS."""
    extent = bounds[1] - bounds[0]
    diagonal = float(np.linalg.norm(extent))
    grid = extent + 2.0 * fod_max_m
    grid[2] = extent[2] + fod_max_m
    fine = min(fod_min_m / 4.0 if fod_min_m > 0 else diagonal, diagonal / 40.0)
    return max(fine, float(np.prod(grid) / MAX_VOXELS) ** (1.0 / 3.0))


def sampling_space(mesh: trimesh.Trimesh, fod_min_m: float, fod_max_m: float,
                   min_altitude_m: float, pitch: float | None = None) -> SamplingSpace:
    """Algorithm 1, lines 1-3: D = dilate(T, S_max) - dilate(T, S_min), above min altitude."""
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    pitch = float(pitch) if pitch else auto_pitch(bounds, fod_min_m, fod_max_m)
    margin = fod_max_m + 2.0 * pitch
    lower = bounds[0] - margin
    lower[2] = min(bounds[0][2], 0.0) - 2.0 * pitch
    upper = bounds[1] + margin
    shape = tuple(int(v) for v in np.ceil((upper - lower) / pitch).astype(int))
    solid = solid_voxels(mesh, lower, pitch, shape)
    if not solid.any():
        raise InputError("the target has no solid voxels: is it empty?")
    distance = ndimage.distance_transform_edt(~solid, sampling=pitch)
    half_diagonal = pitch * np.sqrt(3.0) / 2.0
    # the outer bound is the voxel dilation itself (voxel centres within FOD max); the inner
    # bound is kept loose by half a voxel and checked exactly per sample
    mask = (distance <= fod_max_m) & (distance >= fod_min_m - half_diagonal)
    mask &= ~solid
    z_top = lower[2] + (np.arange(shape[2]) + 1.0) * pitch
    mask &= (z_top >= min_altitude_m)[None, None, :]
    ambiguous = None
    if not mesh.is_watertight:
        mask, ambiguous = _judge_pieces(mask, mesh, lower, pitch)
    space = SamplingSpace(lower, pitch, mask, solid, distance.astype(np.float32), fod_min_m,
                          fod_max_m, min_altitude_m, ambiguous)
    log.info("sampling space: %d voxels of %.3g m, %.4g m^3", int(mask.sum()), pitch,
             space.volume_m3)
    return space


def _judge_pieces(mask: np.ndarray, mesh: trimesh.Trimesh, origin: np.ndarray, pitch: float
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """Judge each connected piece of ``mask`` (X, Y, Z) by the winding numbers of ``mesh`` at
    ``PIECE_SAMPLES`` of its voxels spread over it (``PIECE_BUDGET`` in all, at least 4 each):
    inside (all > 0.5) it is dropped, outside (all <= 0.5) kept; a piece whose samples
    disagree is kept and returned as ambiguous (X, Y, Z) bool, or None when no piece is."""
    labels, count = ndimage.label(mask)
    if count == 0:
        return mask, None
    flat = np.flatnonzero(labels)
    label = labels.ravel()[flat]
    order = np.argsort(label, kind="stable")
    start = np.searchsorted(label[order], np.arange(1, count + 1))
    size = np.diff(np.r_[start, len(order)])
    per = int(np.clip(PIECE_BUDGET // count, 4, PIECE_SAMPLES))
    pick = start[:, None] + (np.arange(per)[None, :] * size[:, None]) // per
    index = np.stack(np.unravel_index(flat[order[pick.ravel()]], mask.shape), axis=1)
    inside = winding_numbers(mesh, voxel_centres(index, origin, pitch)).reshape(count, -1) > 0.5
    drop, mixed = inside.all(axis=1), inside.any(axis=1) & ~inside.all(axis=1)
    log.info("sampling space of an open mesh: %d pieces, %d inside (dropped), %d partly "
             "(tested exactly)", count, int(drop.sum()), int(mixed.sum()))
    ambiguous = np.r_[False, mixed][labels] if mixed.any() else None
    return mask & ~np.r_[False, drop][labels], ambiguous


def feasible(mesh: trimesh.Trimesh, points: np.ndarray, fod_min_m: float, fod_max_m: float,
             min_altitude_m: float, space: SamplingSpace | None = None) -> np.ndarray:
    """Feasibility of positions (K, 3): finite, outside the solid, distance to the surface
    within [fod_min, fod_max], altitude at least ``min_altitude_m`` (and above the ground).

    Without a ``space`` every test is exact. With one, the voxel distance transform decides
    where it is unambiguous: points clearly farther than FOD min (by more than the voxel error)
    skip the exact distance and inside queries (the space holds only voxels outside the
    solid, except its ``ambiguous`` ones, tested exactly), and the outer bound FOD max is the
    voxel dilation itself (a candidate a few centimetres beyond it would see nothing anyway:
    visibility tests the FOD exactly).
    """
    points = np.asarray(points, dtype=np.float64)
    ok = np.isfinite(points).all(axis=1)
    ok[ok] = (points[ok, 2] >= min_altitude_m) & (points[ok, 2] > 0.0)
    exact = ok.copy()
    if space is not None:
        error = 1.5 * np.sqrt(3.0) * space.pitch
        index = np.zeros((len(points), 3), dtype=np.int64)
        index[ok] = np.floor((points[ok] - space.origin) / space.pitch)
        inside_grid = ok & np.all((index >= 0) & (index < space.mask.shape), axis=1)
        ok &= inside_grid
        ok[inside_grid] &= space.mask[tuple(index[inside_grid].T)]
        voxel_distance = np.zeros(len(points))
        voxel_distance[inside_grid] = space.distance[tuple(index[inside_grid].T)]
        exact = ok & (voxel_distance < max(fod_min_m, 2.0 * space.pitch) + error)
        ambiguous = exact.copy()
        if space.ambiguous is not None:
            ambiguous[ok] |= space.ambiguous[tuple(index[ok].T)]
    else:
        ambiguous = exact
    check = np.flatnonzero(exact)
    if len(check):
        _, distance, _ = trimesh.proximity.closest_point(mesh, points[check])
        far_enough = distance >= fod_min_m
        if space is None:
            far_enough &= distance <= fod_max_m
        ok[check[~far_enough]] = False
    check = np.flatnonzero(ok & ambiguous)
    if len(check):
        ok[check[winding_numbers(mesh, points[check]) > 0.5]] = False
    return ok


def uniform_in_space(space: SamplingSpace, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` points (count, 3) uniform in the voxels of the sampling space."""
    pick = space.voxels[rng.integers(0, len(space.voxels), count)]
    return space.origin + (pick + rng.random((count, 3))) * space.pitch


def points_in_view_cones(centroids: np.ndarray, normals: np.ndarray, fod_min_m: float,
                         fod_max_m: float, max_incidence_rad: float,
                         rng: np.random.Generator) -> np.ndarray:
    """One point (K, 3) per row: uniform in the volume of the view cone of the patch with
    that centroid and unit normal (K, 3), half-angle ``max_incidence_rad``, between FOD min
    and FOD max from the centroid."""
    count = len(centroids)
    cos_theta = rng.uniform(np.cos(max_incidence_rad), 1.0, count)
    sin_theta = np.sqrt(np.maximum(0.0, 1.0 - cos_theta**2))
    phi = rng.uniform(0.0, 2.0 * np.pi, count)
    helper = np.where(np.abs(normals[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normals, u)
    direction = (cos_theta[:, None] * normals + sin_theta[:, None]
                 * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
    lo, hi = fod_min_m**3, fod_max_m**3
    radius = np.cbrt(lo + rng.random(count) * (hi - lo))
    return centroids + radius[:, None] * direction


def sample_in_view_cones(space: SamplingSpace, mesh: trimesh.Trimesh, centroids: np.ndarray,
                         normals: np.ndarray, max_incidence_rad: float, count: int,
                         rng: np.random.Generator, max_draws_per_patch: int = 2000
                         ) -> np.ndarray:
    """``count`` feasible positions (<= count, 3) spread evenly over the view cones of K
    patches (centroids, normals (K, 3)): each patch (or ``count`` random ones when K > count)
    gets its share, uniform in the part of its cone that lies in the sampling space, so a
    patch that is visible only from a sliver of the space (an underside near the ground, a
    niche) gets as many candidates as an open one. A patch whose cone yields nothing in
    ``max_draws_per_patch`` draws gets none, and so does a degenerate patch (no unit normal:
    it has no cone, and no camera sees it)."""
    usable = (np.isfinite(centroids).all(axis=1)
              & (np.abs(np.linalg.norm(normals, axis=1) - 1.0) < 1e-3))
    centroids, normals = centroids[usable], normals[usable]
    k = len(centroids)
    if k == 0 or count <= 0:
        return np.zeros((0, 3))
    chosen = rng.permutation(k)[:count] if k > count else np.arange(k)
    quota = np.full(len(chosen), count // len(chosen))
    quota[: count - int(quota.sum())] += 1
    have = np.zeros(len(chosen), dtype=np.int64)
    drawn = np.zeros(len(chosen), dtype=np.int64)
    accepted: list[np.ndarray] = []
    while True:
        need = quota - have
        active = np.flatnonzero((need > 0) & (drawn < max_draws_per_patch))
        if len(active) == 0:
            break
        rate = (have[active] + 1.0) / (drawn[active] + 1.0)
        per = np.minimum(np.ceil(1.5 * need[active] / rate).astype(np.int64),
                         max_draws_per_patch - drawn[active])
        owner = np.repeat(active, per)
        points = points_in_view_cones(centroids[chosen[owner]], normals[chosen[owner]],
                                      space.fod_min_m, space.fod_max_m, max_incidence_rad, rng)
        ok = feasible(mesh, points, space.fod_min_m, space.fod_max_m, space.min_altitude_m,
                      space)
        drawn[active] += per
        owner, points = owner[ok], points[ok]
        # keep at most each patch's remaining need, in draw order
        order = np.argsort(owner, kind="stable")
        owner, points = owner[order], points[order]
        first = np.searchsorted(owner, owner, side="left")
        rank = np.arange(len(owner)) - first
        keep = rank < need[owner]
        accepted.append(points[keep])
        np.add.at(have, owner[keep], 1)
    positions = np.concatenate(accepted) if accepted else np.zeros((0, 3))
    return positions[rng.permutation(len(positions))]


def sample_positions(space: SamplingSpace, mesh: trimesh.Trimesh, count: int,
                     rng: np.random.Generator,
                     accept: Callable[[np.ndarray], np.ndarray] | None = None,
                     max_rounds: int = 40) -> np.ndarray:
    """Algorithm 1, lines 4-7: ``count`` positions (count, 3) uniform in the sampling space.

    Infeasible proposals are rejected (see ``feasible``). With ``accept`` (points (K, 3) ->
    bool (K,)), only the part of the space it accepts is sampled (uniformly, by rejection).
    Fewer than ``count`` positions come back (with a warning) when that part is nearly empty.
    Raises InputError when the space is empty (no viewpoint can satisfy the constraints).
    """
    if len(space.voxels) == 0:
        raise InputError("the sampling space is empty: no position satisfies the FOD and the "
                         "minimum altitude")
    accepted: list[np.ndarray] = []
    have, drawn = 0, 0
    for _ in range(max_rounds):
        rate = (have + 1) / (drawn + 1) if drawn else 1.0
        draw = int(np.clip(1.3 * (count - have) / rate, 64, 500_000))
        points = uniform_in_space(space, rng, draw)
        if accept is not None:
            points = points[accept(points)]
        good = points[feasible(mesh, points, space.fod_min_m, space.fod_max_m,
                               space.min_altitude_m, space)]
        accepted.append(good)
        have += len(good)
        drawn += draw
        if have >= count:
            break
    positions = np.concatenate(accepted)[:count]
    if len(positions) < count:
        log.warning("only %d of %d positions found feasible in the sampling space",
                    len(positions), count)
    return positions

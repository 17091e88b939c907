"""The route planner: a collision-aware visiting order and collision-free legs for a plan.

Everything here is pure numpy/scipy over a trimesh target (no PyBullet):

``ObstacleMap``
    A clearance field on a voxel grid: the planner's solid voxelisation (``solid_voxels``, with
    enclosed cavities whose generalised winding number is ~0 opened up again), its Euclidean
    distance transform, and tight point-to-surface distance bounds (nearest vertex of the finely
    subdivided surface) at the voxel centres of a narrow band around the target. ``clearance``
    is a *lower bound* on the true distance to the target (see ``ObstacleMap.clearance``), so
    every "free" answer is safe.
``takeoff_point``
    A ground spot beside the target, towards the viewpoints.
``plan_route``
    Visiting order by LKH-3 (elkai) on collision-aware leg lengths; each leg straight where the
    segment is free, otherwise A* on the voxel grid plus greedy line-of-sight shortcutting.
``draw_route``, ``route_figure``
    Top and side views of a route (route.png, and the evaluation report's route figure).
"""

from __future__ import annotations

import heapq
import io
import itertools
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy import ndimage
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from vpsim.core import artifacts
from vpsim.core.voxels import MAX_VOXELS, solid_voxels, winding_numbers

log = logging.getLogger(__name__)

_SQRT3 = math.sqrt(3.0)
# A* nodes keep this many voxels of clearance beyond the safety margin, so that the straight
# edge between two neighbouring nodes always passes ``segment_free`` (see ObstacleMap.__init__)
_NODE_EXTRA_VOXELS = 3.0
# surface distances are computed for voxel centres whose voxel distance is below margin + this
_BAND_EXTRA_VOXELS = 4.0
_MAX_SAMPLES_PER_BATCH = 2_000_000


class ObstacleMap:
    """Clearance from the target's solid on a voxel grid covering a box, for collision checks.

    ``bounds`` (2, 3) are the min and max corners of the box the drone may fly in; the grid
    covers that box and the target's bounding box grown by the safety margin plus a few voxels,
    so any point outside the grid is farther than that from the target. ``pitch`` (m) is the
    voxel size; by default a fifth of the safety margin, coarsened so the grid stays at most
    ``sampling.MAX_VOXELS`` voxels. The solid is ``sampling.solid_voxels`` (surface voxels plus
    the enclosed inside, the ground closing an open bottom), except that an enclosed region
    whose generalised winding number is below 1/2 (a cavity: the inside of a hollow shell) is
    free space again.

    Attributes: ``origin`` (3,) lower corner of voxel (0, 0, 0), ``pitch``, ``shape``,
    ``solid`` (X, Y, Z) bool, ``field`` (X, Y, Z) float32: a lower bound of the distance (m)
    from each voxel centre to the target (within a band of margin + 4 voxels at most
    0.3 voxel below the true distance, see ``_surface_distance_lower_bound``; beyond it the
    distance transform minus half a voxel diagonal), ``nodes`` (X, Y, Z) bool: the
    voxels A* may use, ``labels`` their 26-connected components.
    """

    def __init__(self, target: trimesh.Trimesh, bounds: np.ndarray, safety_margin_m: float,
                 min_altitude_m: float, pitch: float | None = None):
        bounds = np.asarray(bounds, dtype=np.float64).reshape(2, 3)
        if safety_margin_m < 0 or not np.isfinite(safety_margin_m):
            raise ValueError(f"safety margin must be a non-negative number, not {safety_margin_m}")
        self.target = target
        self.safety_margin_m = float(safety_margin_m)
        self.min_altitude_m = float(min_altitude_m)
        tb = np.asarray(target.bounds, dtype=np.float64)
        self.target_bounds = tb
        margin = self.safety_margin_m

        def box(h: float) -> tuple[np.ndarray, np.ndarray]:
            pad = margin + (_BAND_EXTRA_VOXELS + 2.0) * h
            lo = np.minimum(bounds[0], tb[0] - pad)
            hi = np.maximum(bounds[1], tb[1] + pad)
            lo[2] = min(lo[2], min(tb[0, 2], 0.0) - 2.0 * h)
            return lo, hi

        if pitch is None:
            diagonal = float(np.linalg.norm(tb[1] - tb[0]))
            h = margin / 5.0 if margin > 0 else diagonal / 100.0
            for _ in range(3):  # the padding depends on the pitch
                lo, hi = box(h)
                h = max(h, float(np.prod(hi - lo) / MAX_VOXELS) ** (1.0 / 3.0))
        else:
            h = float(pitch)
        if not h > 0:
            raise ValueError(f"pitch must be positive, not {h}")
        lo, hi = box(h)
        self.pitch = h
        self.origin = lo
        self.shape = tuple(int(v) for v in np.ceil((hi - lo) / h).astype(int))

        solid = solid_voxels(target, lo, h, self.shape)
        self._open_cavities(solid)
        self.solid = solid
        distance = ndimage.distance_transform_edt(~solid, sampling=h) if solid.any() else \
            np.full(self.shape, np.inf)
        band = ~solid & (distance < margin + _BAND_EXTRA_VOXELS * h)
        fieldv = np.maximum(distance - _SQRT3 / 2.0 * h, 0.0)
        fieldv[solid] = 0.0
        index = np.argwhere(band)
        if len(index):
            fieldv[tuple(index.T)] = self._surface_distance_lower_bound(self._centres(index))
        self.field = fieldv.astype(np.float32)
        z_centre = lo[2] + (np.arange(self.shape[2]) + 0.5) * h
        self.nodes = (self.field >= margin + _NODE_EXTRA_VOXELS * h) & \
            (z_centre >= self.min_altitude_m)[None, None, :]
        self.labels, n_labels = ndimage.label(self.nodes, structure=np.ones((3, 3, 3)))
        log.info("obstacle map: %s voxels of %.3g m, %d band distances, %d free node "
                 "components", "x".join(map(str, self.shape)), h, len(index), n_labels)
        self._astar_grid: tuple | None = None

    # -- construction helpers ---------------------------------------------------------------

    def _centres(self, index: np.ndarray) -> np.ndarray:
        return self.origin + (np.asarray(index) + 0.5) * self.pitch

    def _surface_distance_lower_bound(self, points: np.ndarray) -> np.ndarray:
        """A lower bound (K,) of the distance from ``points`` (K, 3) to the target's surface,
        at most ``eps / sqrt 3`` below it: the distance to the nearest vertex of the surface
        subdivided until no edge is longer than ``eps`` (any point of such a triangle lies
        within eps / sqrt 3 of one of its corners), minus that. ``eps`` is half a voxel, or
        coarser where that would make more than ~200k vertices."""
        mesh = self.target
        eps = max(0.5 * self.pitch, math.sqrt(8.0 * mesh.area / 200_000.0))
        vertices, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces,
                                                       max_edge=eps, max_iter=40)
        distance, _ = cKDTree(vertices).query(points)
        return np.maximum(distance - eps / _SQRT3, 0.0)

    def _open_cavities(self, solid: np.ndarray, max_components: int = 64) -> None:
        """Turn enclosed regions of ``solid`` that lie outside the target (winding number < 1/2
        at their deepest voxel) back into free space, in place. The surface voxels are marked
        as ``solid_voxels`` marks them (same samples), the rest of the fill is split into
        6-connected regions; only the ``max_components`` largest are tested (the others stay
        solid, which is safe)."""
        mesh, h = self.target, self.pitch
        count = int(np.clip(mesh.area / (h / 3.0) ** 2, 10_000, 4_000_000))
        points, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
        points = np.vstack([points, mesh.vertices])
        index = np.floor((points - self.origin) / h).astype(np.int64)
        index = index[np.all((index >= 0) & (index < self.shape), axis=1)]
        surface = np.zeros(self.shape, dtype=bool)
        surface[tuple(index.T)] = True
        interior = solid & ~surface
        labels, n = ndimage.label(interior)
        if n == 0:
            return
        sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
        chosen = np.argsort(-sizes, kind="stable")[:max_components] + 1
        depth = ndimage.distance_transform_edt(interior)
        deepest = np.array(ndimage.maximum_position(depth, labels, chosen)).reshape(-1, 3)
        winding = winding_numbers(mesh, self._centres(deepest))
        opened = chosen[winding < 0.5]
        if len(opened):
            solid[np.isin(labels, opened)] = False
            log.info("obstacle map: %d enclosed cavities are free space", len(opened))

    # -- queries ----------------------------------------------------------------------------

    def clearance(self, points: np.ndarray, decide: float | np.ndarray | None = None
                  ) -> np.ndarray:
        """Distance (K,) in metres from ``points`` (K, 3) to the target's solid, 0 inside.

        Conservative: a lower bound of the true distance. Inside the grid it is
        ``field[c] - |p - centre(c)|`` for the voxel c holding p (the distance is 1-Lipschitz);
        within the band the field is within ~0.3 voxel of the distance at the centre, so the
        bound is at most (sqrt 3 + 0.3) pitch below the truth there (about a voxel typically);
        it never over-estimates. Points outside the grid
        count as free: their clearance is the distance to the target's bounding box (a lower
        bound too), which exceeds the margin by construction.

        With ``decide`` (a threshold, scalar or (K,)), points whose bound is below it but
        could be above it get the exact distance to the surface instead (points in solid
        voxels stay at 0), so a comparison with ``decide`` is exact rather than conservative:
        a viewpoint half a voxel from the margin is not blocked by the grid's coarseness.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rel = (points - self.origin) / self.pitch
        index = np.floor(rel).astype(np.int64)
        inside = np.all((index >= 0) & (index < self.shape), axis=1)
        result = np.empty(len(points))
        if inside.any():
            idx = index[inside]
            offset = np.linalg.norm(rel[inside] - idx - 0.5, axis=1) * self.pitch
            result[inside] = np.maximum(self.field[tuple(idx.T)] - offset, 0.0)
        if (~inside).any():
            p = points[~inside]
            gap = np.maximum(self.target_bounds[0] - p, 0.0) + \
                np.maximum(p - self.target_bounds[1], 0.0)
            result[~inside] = np.linalg.norm(gap, axis=1)
        if decide is not None and inside.any():
            threshold = np.broadcast_to(np.asarray(decide, dtype=np.float64), result.shape)
            error = (_SQRT3 + 0.3) * self.pitch
            unsure = inside & (result < threshold) & (result + error >= threshold)
            unsure[unsure] = ~self.solid[tuple(index[unsure].T)]
            if unsure.any():
                _, exact, _ = trimesh.proximity.closest_point(self.target, points[unsure])
                result[unsure] = exact
        return result

    def is_free(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: clearance >= safety margin and z >= minimum altitude."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return (self.clearance(points, self.safety_margin_m) >= self.safety_margin_m) & \
            (points[:, 2] >= self.min_altitude_m)

    def segment_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether every point of the straight segment a-b is free.

        The segment is sampled at a spacing s <= pitch / 2 (endpoints included); the endpoints
        must be free and the samples in between must clear the margin by s / 2 as well, so the
        points between samples (within s / 2 of one) are free too."""
        return bool(self.segments_free(np.asarray(a)[None], np.asarray(b)[None])[0])

    def segments_free(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``segment_free`` for many segments a, b (K, 3) at once: (K,) bool."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
        result = np.zeros(len(a), dtype=bool)
        if len(a) == 0:
            return result
        ends_free = self.is_free(a) & self.is_free(b)
        length = np.linalg.norm(b - a, axis=1)
        steps = np.maximum(1, np.ceil(length / (0.5 * self.pitch)).astype(np.int64))
        check = np.flatnonzero(ends_free)
        start = 0
        while start < len(check):
            # batches bounded in samples
            total = np.cumsum(steps[check[start:]] + 1)
            stop = start + max(1, int(np.searchsorted(total, _MAX_SAMPLES_PER_BATCH)))
            part = check[start:stop]
            n = steps[part]
            owner = np.repeat(np.arange(len(part)), n - 1)
            first = np.cumsum(n - 1) - (n - 1)
            k = np.arange(len(owner)) - first[owner] + 1  # 1 .. n-1: interior samples
            t = k / n[owner]
            pts = a[part][owner] + t[:, None] * (b[part] - a[part])[owner]
            need = self.safety_margin_m + 0.5 * (length[part] / n)[owner]
            ok = (self.clearance(pts, need) >= need) & (pts[:, 2] >= self.min_altitude_m)
            bad = np.bincount(owner[~ok], minlength=len(part))
            result[part] = bad == 0
            start = stop
        return result

    # -- grid search ------------------------------------------------------------------------

    def _grid(self) -> tuple:
        """The padded node mask as a bytearray plus strides and the 26 neighbour steps."""
        if self._astar_grid is None:
            padded = np.pad(self.nodes, 1, constant_values=False)
            sx, sy, sz = padded.shape
            steps = []
            for dx, dy, dz in itertools.product((-1, 0, 1), repeat=3):
                if dx or dy or dz:
                    steps.append((dx * sy * sz + dy * sz + dz, math.sqrt(dx * dx + dy * dy
                                                                         + dz * dz)))
            self._astar_grid = (bytearray(padded.ravel().tobytes()), (sx, sy, sz), steps)
        return self._astar_grid

    def _flat(self, index: np.ndarray) -> int:
        _, (_, sy, sz), _ = self._grid()
        x, y, z = (int(v) + 1 for v in index)
        return (x * sy + y) * sz + z

    def _unflat(self, flat: list[int]) -> np.ndarray:
        _, (_, sy, sz), _ = self._grid()
        flat = np.asarray(flat, dtype=np.int64)
        x, rest = np.divmod(flat, sy * sz)
        y, z = np.divmod(rest, sz)
        return np.stack([x, y, z], axis=1) - 1

    def snap_candidates(self, point: np.ndarray, radius: int = 5) -> list[tuple[int, int, float]]:
        """A* nodes near ``point`` reachable from it by a free straight segment:
        [(flat index, component label, distance)], nearest first, one per component."""
        point = np.asarray(point, dtype=np.float64)
        base = np.floor((point - self.origin) / self.pitch).astype(np.int64)
        for r in (radius, 2 * radius):
            rng = np.arange(-r, r + 1)
            offsets = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)
            index = base + offsets
            index = index[np.all((index >= 0) & (index < self.shape), axis=1)]
            index = index[self.nodes[tuple(index.T)]]
            if len(index) == 0:
                continue
            centres = self._centres(index)
            dist = np.linalg.norm(centres - point, axis=1)
            order = np.argsort(dist, kind="stable")
            index, centres, dist = index[order], centres[order], dist[order]
            labels = self.labels[tuple(index.T)]
            # test the nearest few per component
            keep = np.zeros(len(index), dtype=bool)
            for lab in np.unique(labels):
                keep[np.flatnonzero(labels == lab)[:50]] = True
            cand = np.flatnonzero(keep)
            free = self.segments_free(np.repeat(point[None], len(cand), axis=0), centres[cand])
            found: dict[int, tuple[int, int, float]] = {}
            for c in cand[free]:
                lab = int(labels[c])
                if lab not in found:
                    found[lab] = (self._flat(index[c]), lab, float(dist[c]))
            if found:
                return sorted(found.values(), key=lambda item: (item[2], item[1]))
        return []

    def astar(self, start: int, goal: int) -> list[int] | None:
        """A* over the 26-connected A* nodes from flat index ``start`` to ``goal`` (both nodes
        of the padded grid, see ``snap_candidates``); edge costs 1, sqrt 2, sqrt 3 voxels, the
        exact 26-neighbour grid distance as heuristic (ties to the deeper node). Returns the
        flat indices of the path or None."""
        grid, (_, sy, sz), steps = self._grid()
        syz = sy * sz
        gx, rest = divmod(goal, syz)
        gy, gz = divmod(rest, sz)
        c1, c2, c3 = _SQRT3 - math.sqrt(2.0), math.sqrt(2.0) - 1.0, 1.0

        def heuristic(node: int) -> float:
            x, r = divmod(node, syz)
            y, z = divmod(r, sz)
            a, b, c = sorted((abs(x - gx), abs(y - gy), abs(z - gz)))
            return c1 * a + c2 * b + c3 * c

        g = {start: 0.0}
        parent = {start: -1}
        closed = set()
        heap = [(heuristic(start), 0.0, start)]
        while heap:
            _, neg_g, node = heapq.heappop(heap)
            if node in closed:
                continue
            if node == goal:
                path = []
                while node != -1:
                    path.append(node)
                    node = parent[node]
                return path[::-1]
            closed.add(node)
            base = -neg_g
            for step, cost in steps:
                nb = node + step
                if not grid[nb] or nb in closed:
                    continue
                ng = base + cost
                if ng < g.get(nb, math.inf):
                    g[nb] = ng
                    parent[nb] = node
                    heapq.heappush(heap, (ng + heuristic(nb), -ng, nb))
        return None

    def shortcut(self, points: np.ndarray) -> np.ndarray:
        """Greedy line-of-sight shortening of a free polyline (K, 3): from each kept vertex jump
        to the farthest later vertex that a free straight segment reaches."""
        points = np.asarray(points, dtype=np.float64)
        out = [points[0]]
        i = 0
        while i < len(points) - 1:
            later = points[i + 1:]
            free = self.segments_free(np.repeat(points[i][None], len(later), axis=0), later)
            hits = np.flatnonzero(free)
            j = i + 1 + (int(hits[-1]) if len(hits) else 0)
            out.append(points[j])
            i = j
        return np.array(out)

    def free_path(self, a: np.ndarray, b: np.ndarray,
                  snaps: tuple[list, list] | None = None) -> np.ndarray | None:
        """A free polyline (K, 3) from a to b: straight when the segment is free, otherwise A*
        between nodes snapped to a and b, shortcut. None when no free path exists on the grid."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        if self.segment_free(a, b):
            return np.array([a, b])
        sa, sb = snaps if snaps is not None else (self.snap_candidates(a),
                                                  self.snap_candidates(b))
        labels_b = {lab: flat for flat, lab, _ in sb}
        for flat_a, lab, _ in sa:
            if lab in labels_b:
                path = self.astar(flat_a, labels_b[lab])
                if path is None:  # cannot happen within one component
                    continue
                centres = self._centres(self._unflat(path))
                return self.shortcut(np.vstack([a, centres, b]))
        return None


def takeoff_point(target: trimesh.Trimesh, obstacle: ObstacleMap,
                  viewpoints: np.ndarray) -> np.ndarray:
    """A take-off spot (3,) on the ground (z = 0) beside the target, towards the viewpoints.

    From the centre of the target's bounding box (in plan view) along the direction to the
    viewpoints' centroid (when the centroid sits over the centre: towards the first viewpoint,
    else +x), the first spot whose vertical column from the ground up to the climb height
    (max(min altitude, safety margin) plus a voxel) has a clearance of at least the safety
    margin plus two voxels: the closest such ground spot outside the target's footprint on
    the side facing the viewpoints.
    """
    viewpoints = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3)
    tb = np.asarray(target.bounds, dtype=np.float64)
    centre = 0.5 * (tb[0, :2] + tb[1, :2])
    size = float(np.linalg.norm(tb[1] - tb[0]))
    direction = np.array([1.0, 0.0])
    candidates = []
    if len(viewpoints):
        candidates = [viewpoints[:, :2].mean(axis=0) - centre, viewpoints[0, :2] - centre]
    for d in candidates:
        if np.linalg.norm(d) > 1e-6 * max(size, 1e-9):
            direction = d / np.linalg.norm(d)
            break
    h = obstacle.pitch
    top = max(obstacle.min_altitude_m, obstacle.safety_margin_m) + h
    column = np.linspace(0.0, top, max(2, int(np.ceil(top / (0.5 * h))) + 1))
    need = obstacle.safety_margin_m + 2.0 * h
    reach = size + 2.0 * need + 10.0 * h
    for r in np.arange(0.0, reach + h, 0.5 * h):
        xy = centre + r * direction
        pts = np.column_stack([np.full(len(column), xy[0]), np.full(len(column), xy[1]),
                               column])
        if np.all(obstacle.clearance(pts) >= need):
            return np.array([xy[0], xy[1], 0.0])
    raise ValueError("no free take-off spot found beside the target")


@dataclass
class Route:
    """A closed tour from the take-off point through the reachable viewpoints.

    ``order`` (V',) indices into the given viewpoints in visiting order; ``legs`` V' + 1
    polylines (K_i, 3): take-off -> first, ..., last -> take-off, each starting at the previous
    stop and ending at the next (the first and last include the vertical climb from and
    descent to the take-off point); ``straight`` per leg whether it is the straight segment
    (climb/descent aside); ``unreachable`` indices of viewpoints with no free path (left out).
    ``est_time_s`` = length / cruise speed + stop time x visited viewpoints (constant speed,
    no acceleration; a hover of ``stop_time_s`` at each viewpoint for the capture)."""

    takeoff: np.ndarray
    order: np.ndarray
    legs: list[np.ndarray]
    length_m: float
    est_time_s: float
    straight: list[bool] = field(default_factory=list)
    unreachable: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cruise_speed_mps: float = 0.0
    stop_time_s: float = 0.0

    @property
    def leg_lengths_m(self) -> list[float]:
        return [polyline_length(leg) for leg in self.legs]

    def to_json(self) -> dict:
        return artifacts.to_jsonable({
            "takeoff": self.takeoff,
            "order": self.order,
            "unreachable": self.unreachable,
            "length_m": self.length_m,
            "est_time_s": self.est_time_s,
            "time_model": "length / cruise speed + stop time per visited viewpoint",
            "cruise_speed_mps": self.cruise_speed_mps,
            "stop_time_s": self.stop_time_s,
            "leg_lengths_m": self.leg_lengths_m,
            "leg_straight": self.straight,
            "n_detoured_legs": int(sum(not s for s in self.straight)),
            "legs": [leg for leg in self.legs],
        })


def polyline_length(points: np.ndarray) -> float:
    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 \
        else 0.0


def _climb_point(obstacle: ObstacleMap, takeoff: np.ndarray) -> np.ndarray:
    """Where the take-off climb ends: the take-off point itself when it is free and a safety
    margin above the ground, else straight above it at max(min altitude, ground + margin)."""
    ground = 0.0
    if obstacle.is_free(takeoff)[0] and takeoff[2] >= ground + obstacle.safety_margin_m:
        return takeoff.copy()
    z = max(obstacle.min_altitude_m, ground + obstacle.safety_margin_m, takeoff[2])
    top = np.array([takeoff[0], takeoff[1], z])
    column = np.linspace(takeoff[2], z, max(2, int(np.ceil((z - takeoff[2])
                                                           / (0.5 * obstacle.pitch))) + 1))
    pts = np.column_stack([np.full(len(column), takeoff[0]), np.full(len(column), takeoff[1]),
                           column])
    if not (obstacle.is_free(top)[0] and np.all(obstacle.clearance(pts)
                                                 >= obstacle.safety_margin_m)):
        raise ValueError("the take-off point's climb column is not clear of the target")
    return top


def _solve_tsp(matrix: np.ndarray, seed: int) -> list[int]:
    """A closed tour (node indices, starting at node 0) by LKH-3 through elkai's public API, on
    the symmetric matrix (N, N) rounded to millimetres. elkai runs LKH with its fixed default
    random seed, so the tour is deterministic; ``seed`` relabels the nodes (a seeded
    permutation that keeps node 0 first) before solving, so that a different seed may give
    another, equally short tour."""
    import elkai

    n = len(matrix)
    if n <= 3:
        return list(range(n))
    weights = np.rint(np.asarray(matrix) * 1000.0).astype(np.int64)
    weights = np.minimum(weights, weights.T)
    order = np.concatenate([[0], 1 + np.random.default_rng(seed).permutation(n - 1)])
    relabelled = weights[np.ix_(order, order)]
    tour = [int(order[i]) for i in elkai.DistanceMatrix(relabelled.tolist()).solve_tsp()[:-1]]
    start = tour.index(0)
    return tour[start:] + tour[:start]


def plan_route(viewpoints: np.ndarray, obstacle: ObstacleMap, takeoff: np.ndarray,
               cruise_speed_mps: float, stop_time_s: float = 3.0, seed: int = 0) -> Route:
    """Plan the closed tour take-off -> viewpoints -> take-off (deterministic).

    ``viewpoints`` (V, 3) must be free (``obstacle.is_free``; filter them first): a ValueError
    names the ones that are not. Leg lengths are collision-aware: the straight distance where
    the straight segment is free, otherwise the length of a free-space path. All pairs are
    checked with vectorised ``segments_free``; blocked pairs first get an upper-bound estimate
    (the shortest chain of free straight segments through other stops, or one A* path where
    the stops' free segments do not connect), LKH (elkai) orders the stops on that matrix, the
    blocked legs of the tour are then planned (A* on the 26-connected voxel nodes + greedy
    line-of-sight shortcutting with ``segment_free``) and their true lengths put back, and the
    order is solved again until every leg of the tour has its planned length (<= 6 rounds).
    Viewpoints that no free path reaches (their free-node component differs from the
    take-off's and no chain of free segments joins them) are left out and listed in
    ``Route.unreachable``.
    """
    viewpoints = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3)
    takeoff = np.asarray(takeoff, dtype=np.float64).reshape(3)
    if not cruise_speed_mps > 0:
        raise ValueError(f"cruise speed must be positive, not {cruise_speed_mps}")
    not_free = np.flatnonzero(~obstacle.is_free(viewpoints))
    if len(not_free):
        raise ValueError(f"{len(not_free)} viewpoints are not free (inside the target, within "
                         f"the safety margin or below the minimum altitude): indices "
                         f"{not_free[:20].tolist()}")
    climb = _climb_point(obstacle, takeoff)
    stops = _Stops(obstacle, np.vstack([climb[None], viewpoints]))
    graph, reachable = stops.joined_graph()
    keep = np.flatnonzero(reachable)
    unreachable = np.flatnonzero(~reachable[1:])
    if len(unreachable):
        log.warning("%d viewpoints are unreachable from the take-off point", len(unreachable))
    tour = stops.tour(keep, graph, seed)
    legs, is_straight = stops.legs(keep, tour)
    if not np.array_equal(climb, takeoff):
        legs[0] = np.vstack([takeoff[None], legs[0]])
        legs[-1] = np.vstack([legs[-1], takeoff[None]])
    if len(tour) == 1:  # no viewpoint: a single degenerate leg
        legs = [np.array([takeoff, takeoff])]
    order = np.array([int(keep[t]) - 1 for t in tour[1:]], dtype=np.int64)
    length = float(sum(polyline_length(leg) for leg in legs))
    est = length / cruise_speed_mps + stop_time_s * len(order)
    return Route(takeoff=takeoff, order=order, legs=legs, length_m=length, est_time_s=est,
                 straight=is_straight, unreachable=unreachable.astype(np.int64),
                 cruise_speed_mps=float(cruise_speed_mps), stop_time_s=float(stop_time_s))


class _Stops:
    """The route's stops (N, 3): the climb point, then the viewpoints; which pairs the
    straight segment joins (``straight`` (N, N) bool), their distances (``euclid`` (N, N) m),
    and the A* snaps and free paths found so far (cached)."""

    def __init__(self, obstacle: ObstacleMap, nodes: np.ndarray) -> None:
        self.obstacle = obstacle
        self.nodes = nodes
        n = len(nodes)
        iu, ju = np.triu_indices(n, 1)
        straight = np.zeros((n, n), dtype=bool)
        straight[iu, ju] = obstacle.segments_free(nodes[iu], nodes[ju])
        straight |= straight.T
        np.fill_diagonal(straight, True)
        self.straight = straight
        self.euclid = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
        self.snaps: dict[int, list] = {}
        self.paths: dict[tuple[int, int], np.ndarray | None] = {}

    def snap(self, i: int) -> list:
        if i not in self.snaps:
            self.snaps[i] = self.obstacle.snap_candidates(self.nodes[i])
        return self.snaps[i]

    def path(self, i: int, j: int) -> np.ndarray | None:
        """A free polyline from stop i to stop j, None when there is none."""
        key = (min(i, j), max(i, j))
        if key not in self.paths:
            a, b = key
            self.paths[key] = None if not self.straight[a, b] and not _share_label(
                self.snap(a), self.snap(b)) else self.obstacle.free_path(
                    self.nodes[a], self.nodes[b], (self.snap(a), self.snap(b)))
        p = self.paths[key]
        if p is None:
            return None
        return p if i <= j else p[::-1]

    def joined_graph(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimate graph (N, N) m (0: no edge): chains of free straight segments, groups
        they leave disconnected joined by A* paths; and which stops it connects to the climb
        point (N,) bool."""
        edges = np.where(self.straight, self.euclid + 1e-9, 0.0)
        np.fill_diagonal(edges, 0.0)
        extra: dict[tuple[int, int], float] = {}
        while True:
            graph = edges.copy()
            for (a, b), length in extra.items():
                graph[a, b] = graph[b, a] = length
            n_comp, comp = csgraph.connected_components(sp.csr_matrix(graph), directed=False)
            reachable = comp == comp[0]
            if reachable.all() or not self._join(n_comp, comp, reachable, extra):
                return graph, reachable

    def _join(self, n_comp: int, comp: np.ndarray, reachable: np.ndarray,
              extra: dict[tuple[int, int], float]) -> bool:
        """Join one component to the climb point's by the shortest pair of stops (nearest
        first) with an A* path; record its length in ``extra``. False when none can be."""
        inside = np.flatnonzero(reachable)
        for c in range(n_comp):
            if c == comp[0]:
                continue
            members = np.flatnonzero(comp == c)
            labels_in = set().union(*({lab for _, lab, _ in self.snap(i)} for i in inside))
            linkable = [m for m in members if {lab for _, lab, _ in self.snap(m)} & labels_in]
            if not linkable:
                continue
            sub = self.euclid[np.ix_(inside, linkable)]
            pairs = sorted(zip(sub.ravel().tolist(), range(sub.size), strict=True))
            for _, flat in pairs:
                a, b = int(inside[flat // len(linkable)]), int(linkable[flat % len(linkable)])
                p = self.path(a, b)
                if p is not None:
                    extra[(a, b)] = polyline_length(p) + 1e-9
                    return True
        return False

    def tour(self, keep: np.ndarray, graph: np.ndarray, seed: int) -> list[int]:
        """The visiting order (indices into ``keep``, the climb point first): LKH on the
        leg lengths, the estimated legs of the tour planned and put back, solved again until
        every leg of the tour has its planned length (<= 6 rounds)."""
        sub = np.ix_(keep, keep)
        estimate = csgraph.shortest_path(sp.csr_matrix(graph[sub]), directed=False)
        matrix = np.where(self.straight[sub], self.euclid[sub], estimate)
        known = self.straight[sub].copy()
        tour = _solve_tsp(matrix, seed)
        for _ in range(6):
            legs_now = zip(tour, tour[1:] + tour[:1], strict=True)
            pending = [(a, b) for a, b in legs_now if not known[a, b]]
            if not pending:
                break
            for a, b in pending:
                p = self.path(int(keep[a]), int(keep[b]))
                matrix[a, b] = matrix[b, a] = polyline_length(p) if p is not None else 1e6
                known[a, b] = known[b, a] = True
            tour = _solve_tsp(matrix, seed)
        return tour

    def legs(self, keep: np.ndarray, tour: list[int]) -> tuple[list[np.ndarray], list[bool]]:
        """The tour's legs (polylines (K_i, 3) m, back to the climb point) and whether each is
        the straight segment."""
        legs: list[np.ndarray] = []
        is_straight: list[bool] = []
        stops = tour + [0] if len(tour) > 1 else [0, 0]
        for a, b in zip(stops[:-1], stops[1:], strict=True):
            i, j = int(keep[a]), int(keep[b])
            p = np.array([self.nodes[i], self.nodes[j]]) if self.straight[i, j] \
                else self.path(i, j)
            if p is None:  # pragma: no cover - reachable stops always have a path
                raise RuntimeError(f"no free path between route stops {i} and {j}")
            legs.append(p)
            is_straight.append(bool(self.straight[i, j]))
        return legs, is_straight


def _share_label(sa: list, sb: list) -> bool:
    return bool({lab for _, lab, _ in sa} & {lab for _, lab, _ in sb})


@dataclass(frozen=True)
class RouteDrawing:
    """What a route figure shows: the target's ``triangles`` (T, 3, 3) m, the ``viewpoints``
    (V, 3) m with their unit ``directions`` (V, 3), the route's ``legs`` (polylines (K_i, 3)
    m) with their ``straight`` flags, the ``takeoff`` point (3,) m (None: none), the
    visiting ``order`` (indices into ``viewpoints``, numbered from 1; empty: no numbers), the
    ``unreachable`` viewpoints (indices) and the ``title``."""

    triangles: np.ndarray
    viewpoints: np.ndarray
    directions: np.ndarray
    legs: list[np.ndarray]
    straight: list[bool]
    takeoff: np.ndarray | None
    order: np.ndarray
    unreachable: np.ndarray
    title: str


def draw_route(drawing: RouteDrawing):
    """A matplotlib Figure (on its own Agg canvas) of ``drawing``: a top view (x, y) and a
    side view (x, z), the target's triangles as a light silhouette, viewpoints with short
    viewing-direction arrows and their visiting numbers, straight legs in blue and detoured
    legs in orange, the take-off point as a green triangle, unreachable viewpoints as red
    crosses."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    everything = np.vstack([drawing.triangles.reshape(-1, 3), drawing.viewpoints]
                           + ([drawing.takeoff[None]] if drawing.takeoff is not None else [])
                           + list(drawing.legs))
    arrow = 0.04 * float(np.linalg.norm(np.ptp(everything, axis=0)))
    fig = Figure(figsize=(14, 7), dpi=110)
    FigureCanvasAgg(fig)
    for panel, (ax_i, ax_j, name) in enumerate(((0, 1, "top view (x, y)"),
                                                (0, 2, "side view (x, z)"))):
        ax = fig.add_subplot(1, 2, panel + 1)
        _route_panel(ax, drawing, (ax_i, ax_j), arrow)
        ax.set_title(name)
        if panel == 0 and ax.get_legend_handles_labels()[0]:  # nothing labelled: no legend
            ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(drawing.title)
    fig.tight_layout()
    return fig


def _route_panel(ax, drawing: RouteDrawing, axes: tuple[int, int], arrow: float) -> None:
    """One panel of :func:`draw_route`: the projection onto the world ``axes`` (i, j)."""
    from matplotlib.collections import PolyCollection

    ax_i, ax_j = axes
    viewpoints, directions = drawing.viewpoints, drawing.directions
    ax.add_collection(PolyCollection(drawing.triangles[:, :, [ax_i, ax_j]], facecolors="0.82",
                                     edgecolors="0.72", linewidths=0.1, zorder=1))
    for leg, is_straight in zip(drawing.legs, drawing.straight, strict=True):
        ax.plot(leg[:, ax_i], leg[:, ax_j], color="tab:blue" if is_straight else
                "tab:orange", linewidth=1.6 if not is_straight else 1.0, zorder=2)
    ax.quiver(viewpoints[:, ax_i], viewpoints[:, ax_j], arrow * directions[:, ax_i],
              arrow * directions[:, ax_j], angles="xy", scale_units="xy", scale=1.0,
              color="tab:purple", width=0.003, zorder=3)
    ax.scatter(viewpoints[:, ax_i], viewpoints[:, ax_j], s=14, color="k", zorder=4)
    for k, v in enumerate(drawing.order):
        ax.annotate(str(k + 1), viewpoints[int(v), [ax_i, ax_j]], xytext=(3, 3),
                    textcoords="offset points", fontsize=7, zorder=5)
    if len(drawing.unreachable):
        bad = viewpoints[drawing.unreachable]
        ax.scatter(bad[:, ax_i], bad[:, ax_j], marker="x", s=40, color="red", zorder=5,
                   label="unreachable")
    if drawing.takeoff is not None:
        ax.scatter([drawing.takeoff[ax_i]], [drawing.takeoff[ax_j]], marker="^", s=90,
                   color="tab:green", edgecolors="k", zorder=6, label="take-off")
    if drawing.legs:
        ax.plot([], [], color="tab:blue", label="straight leg")
        ax.plot([], [], color="tab:orange", label="detour")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("xyz"[ax_i] + " (m)")
    ax.set_ylabel("xyz"[ax_j] + " (m)")
    ax.grid(True, linewidth=0.3)


def route_figure(route: Route, target: trimesh.Trimesh, viewpoints: np.ndarray,
                 directions: np.ndarray, path: Path) -> Path:
    """Write :func:`draw_route`'s PNG of ``route`` over ``target`` to ``path`` atomically;
    ``viewpoints`` (V, 3) m and ``directions`` (V, 3) are those ``route.order`` indexes."""
    fig = draw_route(RouteDrawing(
        np.asarray(target.triangles), np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3),
        np.asarray(directions, dtype=np.float64).reshape(-1, 3), list(route.legs),
        list(route.straight), route.takeoff, route.order, route.unreachable,
        f"route: {len(route.order)} viewpoints, {route.length_m:.1f} m, "
        f"~{route.est_time_s:.0f} s, {sum(not s for s in route.straight)} detours"))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return artifacts.write_bytes(Path(path), buffer.getvalue())

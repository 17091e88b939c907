"""The airspace around a target: clearance from it on a voxel grid, for the planner's
flyability test and the flight's collision checks and free paths (pure numpy/scipy over a
trimesh target, no PyBullet).

``ObstacleMap`` is a clearance field on a voxel grid: the planner's solid voxelisation
(``solid_voxels``, with enclosed cavities whose generalised winding number is ~0 opened up
again), its Euclidean distance transform, and tight point-to-surface distance bounds (nearest
vertex of the finely subdivided surface) at the voxel centres of a narrow band around the
target. ``clearance`` is a *lower bound* on the true distance to the target (see
``ObstacleMap.clearance``), so every "free" answer is safe; ``segments_free`` checks straight
segments, ``free_path`` finds a free polyline (A* on the voxel grid plus greedy line-of-sight
shortcutting). ``airspace_box`` is the box a map covers for a set of positions,
``takeoff_point`` and ``climb_point`` where a flight starts, ``reachable`` which positions the
route can reach from there (the open air, the free-space component of the take-off climb).
"""

from __future__ import annotations

import functools
import heapq
import itertools
import logging
import math

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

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
    ``vpsim.core.voxels.MAX_VOXELS`` voxels. The solid is ``solid_voxels`` (surface voxels plus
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

    @functools.cached_property
    def open_labels(self) -> np.ndarray:
        """The labels (sorted) of the free-node components that reach the grid's sides or
        top: the open air around the target (an enclosed courtyard's nodes are not)."""
        labels = self.labels
        rim = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, -1]]
        found = np.unique(np.concatenate([face.ravel() for face in rim]))
        return found[found > 0]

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


# -- where a flight starts and what it reaches ----------------------------------------------

def airspace_box(target_bounds: np.ndarray, positions: np.ndarray, margin_m: float
                 ) -> np.ndarray:
    """The box (2, 3) m an obstacle map covers for a flight among ``positions`` (K, 3) m around
    a target with ``target_bounds`` (2, 3): both bounding boxes, padded by twice the margin
    plus 5 % of the target's diagonal, from the ground (z = 0) up."""
    target_bounds = np.asarray(target_bounds, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    bounds = np.vstack([target_bounds, positions]) if len(positions) else target_bounds
    box = np.array([bounds.min(axis=0), bounds.max(axis=0)])
    pad = 2.0 * margin_m + 0.05 * float(np.linalg.norm(np.ptp(target_bounds, axis=0)))
    box[0] -= pad
    box[1] += pad
    box[0, 2] = 0.0
    return box


def takeoff_point(target: trimesh.Trimesh, obstacle: ObstacleMap,
                  viewpoints: np.ndarray) -> np.ndarray:
    """A take-off spot (3,) on the ground (z = 0) beside the target, towards the viewpoints.

    From the centre of the target's bounding box (in plan view) along the direction to the
    viewpoints' centroid (when the centroid sits over the centre: towards the first viewpoint,
    else +x), the first spot whose vertical column from the ground up to the climb height
    (max(min altitude, safety margin) plus a voxel) has a clearance of at least the safety
    margin plus two voxels and whose climb point (``climb_point``) snaps to the open air
    (``ObstacleMap.open_labels``: not an enclosed courtyard): the closest such ground spot
    outside the target's footprint on the side facing the viewpoints.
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
        spot = np.array([xy[0], xy[1], 0.0])
        if np.all(obstacle.clearance(pts) >= need) and np.isin(
                [lab for _, lab, _ in obstacle.snap_candidates(climb_point(obstacle, spot))],
                obstacle.open_labels).any():
            return spot
    raise ValueError("no free take-off spot found beside the target")


def climb_point(obstacle: ObstacleMap, takeoff: np.ndarray) -> np.ndarray:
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


def reachable(obstacle: ObstacleMap, points: np.ndarray, radius: int = 4) -> np.ndarray:
    """Which ``points`` (K, 3) m a flight from the take-off point reaches: (K,) bool, free
    (``is_free``) and joined by a free straight segment to an A* node of the open air
    (``ObstacleMap.open_labels``, where ``takeoff_point``'s climb snaps to), so that
    ``snap_candidates`` finds that component and ``free_path`` (and the route) a path.

    A point whose own voxel is such a node is joined to its centre (the node's clearance
    exceeds the margin by 3 voxels); the others are tried against their nearest such node
    within ``radius`` voxels (one batch of segments), and snapped one by one where that
    fails. Conservative: a point the route could only reach by a straight chain through
    other points of a pocket without nodes counts as unreachable."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    labels = obstacle.open_labels
    result = obstacle.is_free(points) if len(labels) else np.zeros(len(points), dtype=bool)
    index = np.floor((points - obstacle.origin) / obstacle.pitch).astype(np.int64)
    inside = np.all((index >= 0) & (index < obstacle.shape), axis=1)
    own = np.zeros(len(points), dtype=np.int64)
    own[inside] = obstacle.labels[tuple(index[inside].T)]
    rest = np.flatnonzero(result & ~np.isin(own, labels))
    if len(rest):
        near = _nearest_nodes(obstacle, points[rest], labels, radius)
        joined = np.isfinite(near[:, 0])
        joined[joined] = obstacle.segments_free(points[rest][joined], near[joined])
        for i in rest[~joined]:
            found = [lab for _, lab, _ in obstacle.snap_candidates(points[i])]
            result[i] = bool(np.isin(found, labels).any())
    return result


def _nearest_nodes(obstacle: ObstacleMap, points: np.ndarray, labels: np.ndarray,
                   radius: int) -> np.ndarray:
    """The centre (K, 3) m of the nearest A* node with one of ``labels`` within ``radius``
    voxels of each of ``points`` (K, 3) m (NaN where there is none)."""
    rng = np.arange(-radius, radius + 1)
    offsets = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)
    base = np.floor((points - obstacle.origin) / obstacle.pitch).astype(np.int64)
    out = np.full(points.shape, np.nan)
    step = max(1, 500_000 // len(offsets))
    for lo in range(0, len(points), step):
        index = base[lo:lo + step, None, :] + offsets[None]  # (B, O, 3)
        valid = np.all((index >= 0) & (index < obstacle.shape), axis=2)
        clipped = np.clip(index, 0, np.array(obstacle.shape) - 1)
        valid &= np.isin(obstacle.labels[tuple(np.moveaxis(clipped, 2, 0))], labels)
        centres = obstacle.origin + (index + 0.5) * obstacle.pitch
        dist = np.where(valid, np.linalg.norm(centres - points[lo:lo + step, None], axis=2),
                        np.inf)
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(best))
        found = np.isfinite(dist[rows, best])
        out[lo:lo + step][found] = centres[rows, best][found]
    return out

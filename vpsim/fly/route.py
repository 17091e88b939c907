"""The route of a flight: a collision-aware visiting order and collision-free legs through a
plan's viewpoints (pure numpy/scipy over the obstacle map, no PyBullet).

``plan_route``
    Visiting order by LKH-3 (elkai) on collision-aware leg lengths; each leg straight where the
    segment is free, otherwise a free path of the obstacle map
    (:meth:`vpsim.scene.airspace.ObstacleMap.free_path`), from the take-off spot of
    :func:`vpsim.scene.airspace.takeoff_point`.
``Route``
    The tour planned (route.json); :mod:`vpsim.fly.route_figure` draws it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from vpsim.core import artifacts
from vpsim.scene.airspace import ObstacleMap, climb_point

log = logging.getLogger(__name__)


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
    climb = climb_point(obstacle, takeoff)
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

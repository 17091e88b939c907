"""The route of a flight: a collision-aware visiting order and collision-free legs through a
plan's viewpoints (pure numpy/scipy over the obstacle map, no PyBullet).

``plan_route``
    Visiting order by LKH-3 (elkai) on collision-aware leg lengths; each leg straight where the
    segment is free, otherwise a free path of the obstacle map
    (:meth:`vpsim.scene.airspace.ObstacleMap.free_path`), from the take-off spot of
    :func:`vpsim.scene.airspace.takeoff_point`.
    With a battery budget, the tour is split into sorties that each start and end at the
    take-off point (route first, cluster second: :func:`vpsim.fly.sorties.split_tour` on the
    LKH order, both ways round).
``Route``
    The tour planned (route.json); :mod:`vpsim.fly.route_figure` draws it.
``polyline_time_s``
    The time model of a leg: every straight segment flown with the trapezoidal speed profile
    of the flight (:class:`vpsim.fly.session.PathProfile`), at rest at its corners.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from vpsim.core import artifacts
from vpsim.fly.sorties import split_tour
from vpsim.scene.airspace import ObstacleMap, climb_point

log = logging.getLogger(__name__)

ACCELERATION_MPS2 = 1.5  # of the flight's speed profile (gentle, as for photography)
MAX_ROUNDS = 6  # of re-solving with the planned lengths of the legs an estimate stood for


@dataclass(frozen=True)
class Sortie:
    """One flight of a route from the take-off point and back: ``order`` (k,) indices into
    the route's viewpoints in visiting order, its k + 1 ``legs`` (polylines (K_i, 3) m) with
    their ``straight`` flags, and its estimated flight time ``est_time_s``."""

    order: np.ndarray
    legs: list[np.ndarray]
    straight: list[bool]
    est_time_s: float

    @property
    def length_m(self) -> float:
        return float(sum(polyline_length(leg) for leg in self.legs))

    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """The sortie as one polyline (K, 3) m, its legs joined, and the vertex index of each
        viewpoint on it (k,), in visiting order."""
        points, at = [np.asarray(self.legs[0], dtype=np.float64)], []
        for leg in self.legs[1:]:
            at.append(sum(len(x) for x in points) - 1)
            points.append(np.asarray(leg, dtype=np.float64)[1:])
        return np.vstack(points), np.array(at, dtype=np.int64)


@dataclass
class Route:
    """Closed tours (sorties) from the take-off point through the reachable viewpoints.

    ``order`` (V',) indices into the given viewpoints in visiting order; ``legs`` V' + S
    polylines (K_i, 3), sortie by sortie: take-off -> first, ..., last -> take-off, each
    starting at the previous stop and ending at the next (the first and last of a sortie
    include the vertical climb from and descent to the take-off point); ``straight`` per leg
    whether it is the straight segment (climb/descent aside); ``unreachable`` indices of
    viewpoints with no free path (left out); ``sortie_sizes`` (S,) the viewpoints of each
    sortie (empty: one sortie, all of them); ``budget_s`` the flight time one battery allows
    (None: no limit). ``est_time_s``: every leg's :func:`polyline_time_s` at the cruise speed
    plus a hover of ``stop_time_s`` at each viewpoint for the capture (the flight time, the
    battery swaps between sorties not included)."""

    takeoff: np.ndarray
    order: np.ndarray
    legs: list[np.ndarray]
    length_m: float
    est_time_s: float
    straight: list[bool] = field(default_factory=list)
    unreachable: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cruise_speed_mps: float = 0.0
    stop_time_s: float = 0.0
    sortie_sizes: list[int] = field(default_factory=list)
    budget_s: float | None = None

    @property
    def leg_lengths_m(self) -> list[float]:
        return [polyline_length(leg) for leg in self.legs]

    def sorties(self) -> list[Sortie]:
        """The route's sorties, in flying order (one when ``sortie_sizes`` is empty)."""
        sizes = self.sortie_sizes or [len(self.order)]
        out, stop, leg = [], 0, 0
        for size in sizes:
            legs = self.legs[leg:leg + size + 1]
            out.append(Sortie(self.order[stop:stop + size], legs,
                              list(self.straight[leg:leg + size + 1]),
                              sum(polyline_time_s(p, self.cruise_speed_mps) for p in legs)
                              + self.stop_time_s * size))
            stop, leg = stop + size, leg + size + 1
        return out

    def to_json(self) -> dict:
        sorties = self.sorties()
        return artifacts.to_jsonable({
            "takeoff": self.takeoff,
            "order": self.order,
            "unreachable": self.unreachable,
            "length_m": self.length_m,
            "est_time_s": self.est_time_s,
            "time_model": "every straight segment at the cruise speed with a trapezoidal "
                          f"profile ({ACCELERATION_MPS2:g} m/s^2, at rest at corners), plus "
                          "the stop time per visited viewpoint",
            "cruise_speed_mps": self.cruise_speed_mps,
            "stop_time_s": self.stop_time_s,
            "budget_s": self.budget_s,
            "n_sorties": len(sorties),
            "sorties": [{"order": x.order, "n_viewpoints": len(x.order),
                         "length_m": x.length_m, "est_time_s": x.est_time_s}
                        for x in sorties],
            "leg_lengths_m": self.leg_lengths_m,
            "leg_straight": self.straight,
            "n_detoured_legs": int(sum(not s for s in self.straight)),
            "legs": [leg for leg in self.legs],
        })


def polyline_length(points: np.ndarray) -> float:
    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 \
        else 0.0


def segment_time_s(length_m: float, speed_mps: float,
                   accel_mps2: float = ACCELERATION_MPS2) -> float:
    """The time (s) of a straight segment flown from rest to rest: accelerating at
    ``accel_mps2`` up to ``speed_mps`` (if it is long enough), cruising, decelerating."""
    ramp = speed_mps / accel_mps2
    if length_m >= speed_mps * ramp:  # reaches cruise speed
        return length_m / speed_mps + ramp
    return 2.0 * float(np.sqrt(max(length_m, 0.0) / accel_mps2))


def polyline_time_s(points: np.ndarray, speed_mps: float,
                    accel_mps2: float = ACCELERATION_MPS2) -> float:
    """The time (s) of a polyline (K, 3) m flown segment by segment with
    :func:`segment_time_s` (at rest at every corner)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return float(sum(segment_time_s(x, speed_mps, accel_mps2) for x in lengths if x > 1e-9))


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
               cruise_speed_mps: float, stop_time_s: float = 3.0, seed: int = 0,
               budget_s: float | None = None) -> Route:
    """Plan the closed tour take-off -> viewpoints -> take-off (deterministic), split into
    sorties of at most ``budget_s`` flight time each when one tour takes longer.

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
    ``Route.unreachable``. The sorties (see :func:`_split`) split the LKH order; a
    viewpoint no battery reaches and returns from raises ValueError naming it.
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
    nodes = [int(keep[t]) for t in tour[1:]]  # the viewpoints' stops in visiting order
    timing = _Timing(stops, takeoff, float(cruise_speed_mps), float(stop_time_s))
    groups = [nodes] if budget_s is None or timing.sortie_s(nodes) <= budget_s \
        else _split(timing, nodes, graph, keep, float(budget_s))
    legs: list[np.ndarray] = []
    is_straight: list[bool] = []
    for group in groups:
        for a, b in zip([0, *group], [*group, 0], strict=True):
            legs.append(stops.leg(a, b))
            is_straight.append(bool(stops.straight[a, b]))
        if not np.array_equal(climb, takeoff):
            start = len(legs) - len(group) - 1
            legs[start] = np.vstack([takeoff[None], legs[start]])
            legs[-1] = np.vstack([legs[-1], takeoff[None]])
    if not nodes:  # no viewpoint: a single degenerate leg
        legs, is_straight = [np.array([takeoff, takeoff])], [True]
    order = np.array([n - 1 for group in groups for n in group], dtype=np.int64)
    route = Route(takeoff=takeoff, order=order, legs=legs,
                  length_m=float(sum(polyline_length(leg) for leg in legs)), est_time_s=0.0,
                  straight=is_straight, unreachable=unreachable.astype(np.int64),
                  cruise_speed_mps=float(cruise_speed_mps), stop_time_s=float(stop_time_s),
                  sortie_sizes=[len(g) for g in groups],
                  budget_s=None if budget_s is None else float(budget_s))
    route.est_time_s = float(sum(x.est_time_s for x in route.sorties()))
    if len(groups) > 1:
        log.info("route: %d sorties of at most %.0f s (%s s)", len(groups), budget_s,
                 ", ".join(f"{x.est_time_s:.0f}" for x in route.sorties()))
    return route


class _Timing:
    """Flight times (s) between the route's stops (``_Stops``; 0: the climb point over the
    take-off point): a leg's :func:`polyline_time_s` at ``speed``, the climb from and the
    descent to the take-off point, ``stop_s`` at each viewpoint."""

    def __init__(self, stops: _Stops, takeoff: np.ndarray, speed: float, stop_s: float) -> None:
        self.stops, self.speed, self.stop_s = stops, speed, stop_s
        self.vertical_s = segment_time_s(float(np.linalg.norm(stops.nodes[0] - takeoff)),
                                         speed)

    def leg_s(self, a: int, b: int) -> float:
        """The planned leg's time from stop a to stop b (the climb or descent included)."""
        return polyline_time_s(self.stops.leg(a, b), self.speed) + (
            self.vertical_s if 0 in (a, b) else 0.0)

    def sortie_s(self, nodes: list[int]) -> float:
        """The flight time of a sortie through ``nodes`` (stops) in order."""
        path = [0, *nodes, 0]
        return sum(self.leg_s(a, b) for a, b in zip(path[:-1], path[1:], strict=True)) \
            + self.stop_s * len(nodes)


def _split(timing: _Timing, nodes: list[int], graph: np.ndarray, keep: np.ndarray,
           budget_s: float) -> list[list[int]]:
    """The visiting order ``nodes`` (stops) split into sorties of at most ``budget_s`` each
    with the least total flight time (:func:`vpsim.fly.sorties.split_tour`, both ways round).
    The legs out to and back from a viewpoint are estimated first (the estimate graph's
    shortest path from the climb point, as one segment), the sorties' first and last legs
    then planned and their times put back, until the split uses only planned legs (<= 6
    rounds)."""
    stops, n = timing.stops, len(nodes)
    home = csgraph.shortest_path(sp.csr_matrix(graph[np.ix_(keep, keep)]), directed=False,
                                 indices=0)
    where = {int(k): i for i, k in enumerate(keep)}
    travel = np.zeros((n + 1, n + 1))  # 0: the take-off point; k: nodes[k - 1]
    for k, node in enumerate(nodes, start=1):
        straight = bool(stops.straight[0, node])
        length = stops.euclid[0, node] if straight else home[where[node]]
        travel[0, k] = travel[k, 0] = timing.vertical_s + segment_time_s(length, timing.speed)
        if k < n:
            travel[k, k + 1] = travel[k + 1, k] = timing.leg_s(node, nodes[k])
    planned = np.zeros(n + 1, dtype=bool)
    service = np.full(n, timing.stop_s)
    for _ in range(MAX_ROUNDS):
        forward = split_tour(np.arange(1, n + 1), travel, service, budget_s)
        backward = split_tour(np.arange(n, 0, -1), travel, service, budget_s)
        best = forward if forward.total_s <= backward.total_s else backward
        ends = np.unique(np.concatenate([[s[0], s[-1]] for s in best.stops]))
        pending = ends[~planned[ends]]
        if not len(pending):
            break
        for k in pending:
            out, back = timing.leg_s(0, nodes[k - 1]), timing.leg_s(nodes[k - 1], 0)
            travel[0, k], travel[k, 0] = out, back
            planned[k] = True
    return [[nodes[k - 1] for k in s] for s in best.stops]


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

    def leg(self, i: int, j: int) -> np.ndarray:
        """The leg (polyline (K, 3) m) from stop i to stop j: the straight segment where it
        is free, else the free path."""
        if self.straight[i, j]:
            return np.array([self.nodes[i], self.nodes[j]])
        p = self.path(i, j)
        if p is None:  # pragma: no cover - reachable stops always have a path
            raise RuntimeError(f"no free path between route stops {i} and {j}")
        return p


def _share_label(sa: list, sb: list) -> bool:
    return bool({lab for _, lab, _ in sa} & {lab for _, lab, _ in sb})

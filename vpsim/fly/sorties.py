"""Battery sorties: a tour split into flights that each start and end at the take-off point and
fit one battery (route first, cluster second).

Times are seconds. ``travel`` (n + 1, n + 1) is the flying time between stops, index 0 the
take-off point and 1..n the viewpoints (it need not be symmetric); ``service`` (n,) the time
spent at each viewpoint (settling and capture); ``budget_s`` the usable flight time of one
battery (its endurance less the reserve).

``split_tour``
    The best split of a given visiting order into sorties (Beasley's split: a shortest path
    over the order's break points, each arc one sortie that fits the budget): exact for that
    order, O(n^2).
``best_sorties``
    For a few viewpoints (at most ``EXACT_MAX``), the optimum over every order and partition:
    the shortest closed tour of every subset (Held-Karp), then the best partition of the
    viewpoints into subsets whose tours fit the budget.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EXACT_MAX = 10  # best_sorties' limit: 3^n partitions, 2^n n^2 tour states


@dataclass(frozen=True)
class Sorties:
    """Flights from the take-off point and back: ``stops`` per sortie the viewpoints (1..n)
    in visiting order, ``times_s`` (S,) each sortie's flight time (travel and service)."""

    stops: list[np.ndarray]
    times_s: np.ndarray

    @property
    def total_s(self) -> float:
        return float(self.times_s.sum())


def sortie_time(stops: np.ndarray, travel: np.ndarray, service: np.ndarray) -> float:
    """The flight time of one sortie: take-off point, ``stops`` (indices 1..n) in order, back."""
    path = np.concatenate([[0], np.asarray(stops, dtype=np.int64), [0]])
    return float(travel[path[:-1], path[1:]].sum() + service[path[1:-1] - 1].sum())


def split_tour(order: np.ndarray, travel: np.ndarray, service: np.ndarray,
               budget_s: float) -> Sorties:
    """The split of the visiting ``order`` (n,) (indices 1..n) into consecutive sorties that
    each fit ``budget_s`` with the least total flight time. A viewpoint no sortie can reach
    and return from within the budget raises ValueError naming it."""
    order = np.asarray(order, dtype=np.int64)
    n = len(order)
    service = np.asarray(service, dtype=np.float64)
    if n == 0:
        return Sorties([], np.zeros(0))
    legs = np.concatenate([[0.0], np.cumsum(travel[order[:-1], order[1:]])])  # to stop k
    served = np.concatenate([[0.0], np.cumsum(service[order - 1])])  # stops before k
    out, back = travel[0, order], travel[order, 0]
    best = np.full(n + 1, np.inf)
    best[0] = 0.0
    start = np.zeros(n + 1, dtype=np.int64)
    for j in range(1, n + 1):  # sorties order[i:j]
        i = np.arange(j)
        cost = out[i] + (legs[j - 1] - legs[i]) + (served[j] - served[i]) + back[j - 1]
        total = np.where(cost <= budget_s, best[i] + cost, np.inf)
        start[j] = int(np.argmin(total))
        best[j] = total[start[j]]
        if not np.isfinite(best[j]):
            alone = out[j - 1] + service[order[j - 1] - 1] + back[j - 1]
            raise ValueError(f"viewpoint {int(order[j - 1])} needs {alone:.0f} s from the "
                             f"take-off point and back, more than one battery "
                             f"({budget_s:.0f} s)")
    cuts = [n]
    while cuts[-1] > 0:
        cuts.append(int(start[cuts[-1]]))
    cuts.reverse()
    stops = [order[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    return Sorties(stops, np.array([sortie_time(s, travel, service) for s in stops]))


def best_sorties(travel: np.ndarray, service: np.ndarray, budget_s: float) -> Sorties:
    """The sorties of least total flight time over every visiting order and partition of the
    n <= EXACT_MAX viewpoints; ValueError when one cannot be flown within the budget."""
    n = len(travel) - 1
    if n > EXACT_MAX:
        raise ValueError(f"{n} viewpoints: the exact sorties take at most {EXACT_MAX}")
    tour_time, tour_stops = _subset_tours(np.asarray(travel, float), np.asarray(service, float))
    full = (1 << n) - 1
    best = np.full(1 << n, np.inf)
    best[0] = 0.0
    pick = np.zeros(1 << n, dtype=np.int64)
    for subset in range(1, full + 1):
        low = subset & -subset
        rest = subset & ~low
        part = rest
        while True:  # every part of ``rest``, with the lowest viewpoint added
            sortie = part | low
            if tour_time[sortie] <= budget_s and best[subset ^ sortie] + tour_time[sortie] \
                    < best[subset]:
                best[subset] = best[subset ^ sortie] + tour_time[sortie]
                pick[subset] = sortie
            if part == 0:
                break
            part = (part - 1) & rest
    if not np.isfinite(best[full]):
        raise ValueError(f"a viewpoint cannot be flown within one battery ({budget_s:.0f} s)")
    stops, subset = [], full
    while subset:
        stops.append(tour_stops[pick[subset]])
        subset ^= pick[subset]
    return Sorties(stops, np.array([tour_time[_mask(s)] for s in stops]))


def _subset_tours(travel: np.ndarray, service: np.ndarray
                  ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Held-Karp over the viewpoints 1..n: for every subset (bit k: viewpoint k + 1) the
    least time of a closed tour from the take-off point through it, and that tour's stops."""
    n = len(travel) - 1
    size = 1 << n
    reach = np.full((size, n), np.inf)  # take-off point, the subset, ending at viewpoint j
    came = np.full((size, n), -1, dtype=np.int64)
    for j in range(n):
        reach[1 << j, j] = travel[0, j + 1] + service[j]
    for subset in range(1, size):
        for j in np.flatnonzero(reach[subset] < np.inf):
            for k in range(n):
                if subset >> k & 1:
                    continue
                nxt = subset | 1 << k
                time = reach[subset, j] + travel[j + 1, k + 1] + service[k]
                if time < reach[nxt, k]:
                    reach[nxt, k], came[nxt, k] = time, j
    closed = reach + travel[1:, 0][None, :]
    tour_time = np.full(size, np.inf)
    tour_time[1:] = closed[1:].min(axis=1)
    stops: dict[int, np.ndarray] = {}
    for subset in range(1, size):
        j, path, rest = int(np.argmin(closed[subset])), [], subset
        while j >= 0:
            path.append(j + 1)
            j, rest = int(came[rest, j]), rest ^ (1 << j)
        stops[subset] = np.array(path[::-1], dtype=np.int64)
    return tour_time, stops


def _mask(stops: np.ndarray) -> int:
    return int(sum(1 << (int(s) - 1) for s in stops))

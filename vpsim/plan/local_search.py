"""Local search after the greedy (:func:`improve_cover`): redundant views, two-for-one swaps,
destroy and repair, on one :class:`~vpsim.plan.tally.Tally`. Arrays as in
:mod:`vpsim.plan.cover`."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from vpsim.core.arrays import concat_ranges
from vpsim.plan.cover import CoverProblem
from vpsim.plan.greedy import complete_cover
from vpsim.plan.tally import Tally


@dataclass
class ImproveStats:
    """What :func:`improve_cover` did: counts before/after, moves made, time, why it stopped."""

    before: int
    after: int = 0
    removed_redundant: int = 0
    two_for_one: int = 0
    rounds: int = 0
    rounds_improving: int = 0
    time_s: float = 0.0
    stopped: str = "converged"
    visited: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # ^ rows that were in some accepted selection (the ILP's pool prefers them); not saved

    def to_json(self) -> dict:
        return {"before": self.before, "after": self.after,
                "removed_redundant": self.removed_redundant, "two_for_one": self.two_for_one,
                "repair_rounds": self.rounds, "repair_rounds_improving": self.rounds_improving,
                "time_s": round(self.time_s, 4), "stopped": self.stopped}


def improve_cover(problem: CoverProblem, selected: np.ndarray, rounds: int = 300,
                  time_limit_s: float = 30.0, seed: int = 0
                  ) -> tuple[np.ndarray, ImproveStats]:
    """Shrink a feasible cover ``selected`` (K,) rows; every requirement stays met.

    1. Remove redundant views (a view whose removal keeps every patch's requirement), the one
       seeing the fewest patches first (ties: lowest row). One pass is maximal: removals only
       lower counts, so a view that could not go cannot go later.
    2. Two-for-one swaps: for each pair of selected views (a, b) look for an unselected c such
       that the selection minus a and b plus c meets every requirement (the lowest such c);
       after each swap, step 1 again, until a sweep over all pairs finds none. This includes
       every "one-for-one swap that frees another view".
    3. ``rounds`` rounds of destroy and repair (a swap of 1-3 views for the greedy's choice):
       remove a random selected view and its 0-2 nearest neighbours (most patches shared),
       complete the cover greedily without the first (random tie-breaks), then step 1. A
       round is kept when the count does not grow (so equal-count moves walk the plateau);
       the best cover seen is returned, then step 2 runs on it.

    The selection's counts live in one :class:`Tally`, changed by the moves and undone
    exactly when a round is not kept. Random choices come from ``seed``: the same input gives
    the same cover, unless ``time_limit_s`` cuts it short (checked between moves; then
    ``stopped`` says so). Returns the new selection (the kept views in their old order, then
    the added ones).
    """
    start = time.perf_counter()
    deadline = start + time_limit_s
    rng = np.random.default_rng(seed)
    m = problem.shape[0]
    selected = np.asarray(selected, dtype=np.int64)
    tally = Tally(problem, selected)
    order = list(selected.tolist())
    stats = ImproveStats(before=len(selected))
    per_row = np.diff(problem.csr.indptr)

    def timed_out() -> bool:
        if time.perf_counter() > deadline:
            stats.stopped = "time limit"
            return True
        return False

    stats.removed_redundant += len(_remove_redundant(tally, per_row))
    stats.two_for_one += _two_for_one(tally, order, per_row, stats, timed_out)
    best_mask, best_order = tally.mask.copy(), list(order)
    visited = tally.mask.copy()
    for _ in range(rounds):
        if timed_out():
            break
        stats.rounds += 1
        rows = np.flatnonzero(tally.mask)
        if len(rows) == 0:
            break
        seed_row = int(rows[rng.integers(len(rows))])
        shared = _shared_patches(problem, rows, seed_row)
        shared[rows == seed_row] = -1
        k = int(rng.integers(0, 3))
        near = np.argsort(-shared, kind="stable")[:k]
        out = np.r_[seed_row, rows[near[shared[near] > 0]]].astype(np.int64)
        tally.checkpoint()
        for row in out:
            tally.remove(int(row))
        region = np.unique(problem.csr.indices[concat_ranges(problem.csr.indptr[out],
                                                       problem.csr.indptr[out + 1])])
        banned = tally.mask.copy()
        banned[seed_row] = True
        added = complete_cover(tally, region, banned, 0.49 * rng.random(m))
        if len(tally.open_patches(region)):  # the region cannot be completed without the seed
            tally.rollback()
            continue
        _remove_redundant(tally, per_row, rng.permutation(m))
        if tally.size > len(rows):
            tally.rollback()
            continue
        tally.commit()
        visited |= tally.mask
        order = [r for r in dict.fromkeys(order + added) if tally.mask[r]]
        if tally.size < best_mask.sum():
            best_mask, best_order = tally.mask.copy(), list(order)
            stats.rounds_improving += 1
    if not np.array_equal(best_mask, tally.mask):
        tally = Tally(problem, np.flatnonzero(best_mask))
    order = best_order
    if stats.rounds and not timed_out():
        stats.two_for_one += _two_for_one(tally, order, per_row, stats, timed_out)
    result = np.array([r for r in dict.fromkeys(order) if tally.mask[r]], dtype=np.int64)
    stats.after = len(result)
    stats.visited = np.flatnonzero(visited | tally.mask)
    stats.time_s = time.perf_counter() - start
    return result, stats


def _shared_patches(problem: CoverProblem, rows: np.ndarray, row: int) -> np.ndarray:
    """How many patches each of ``rows`` (K,) shares with ``row``, (K,) int64."""
    indptr = problem.csr.indptr
    mark = np.zeros(problem.shape[1], dtype=bool)
    mark[problem.row_patches(row)] = True
    seen = mark[problem.csr.indices[concat_ranges(indptr[rows], indptr[rows + 1])]]
    owner = np.repeat(np.arange(len(rows)), np.diff(indptr)[rows])
    return np.bincount(owner[seen], minlength=len(rows))


def _remove_redundant(tally: Tally, per_row: np.ndarray, tiebreak: np.ndarray | None = None
                      ) -> list[int]:
    """Drop redundant rows from the selection, fewest patches seen (``per_row`` (M,)) first
    (ties: ``tiebreak`` (M,) ascending, else lowest row); returns the rows dropped.

    The first redundant row in that order goes, then the next: the same as one pass in that
    order, since a row that cannot go cannot go later (removals only lower counts)."""
    rows = np.flatnonzero(tally.mask)
    second = rows if tiebreak is None else tiebreak[rows]
    rank = np.zeros(tally.problem.shape[0], dtype=np.int64)
    rank[rows[np.lexsort((second, per_row[rows]))]] = np.arange(len(rows))
    dropped: list[int] = []
    while True:
        rows, redundant = tally.redundant()
        if not redundant.any():
            return dropped
        goes = rows[redundant]
        row = int(goes[np.argmin(rank[goes])])
        tally.remove(row)
        dropped.append(row)


def _two_for_one(tally: Tally, order: list[int], per_row: np.ndarray, stats: ImproveStats,
                 timed_out) -> int:
    """Step 2 of :func:`improve_cover` on ``tally`` and ``order`` (both changed in place)."""
    swaps = 0
    while (swap := _first_swap(tally, order, timed_out)) is not None:
        a, b, c = swap
        tally.remove(a)
        tally.remove(b)
        tally.add(c)
        order.append(c)
        swaps += 1
        stats.removed_redundant += len(_remove_redundant(tally, per_row))
    return swaps


def _first_swap(tally: Tally, order: list[int], timed_out) -> tuple[int, int, int] | None:
    """The first pair (a, b) of selected rows, in ``order`` (a before b), with a stand-in c
    (the lowest unselected row such that the selection - {a, b} + {c} meets every
    requirement), as (a, b, c); None when there is none or time ran out.

    Screen: when a alone leaves the patches D_a short, any stand-in for a pair with a must
    see all of D_a (removing b too only lowers counts, and a row helps only where it looks),
    so only pairs with a common such candidate are tried, exactly (:func:`_stand_in`)."""
    p = tally.problem
    m = p.shape[0]
    rows, patch, owner = tally.removal_shortfall()
    k = len(rows)
    if k < 2:
        return None
    short = sp.csc_matrix((np.ones(len(patch), dtype=np.int32), (patch, owner)),
                          shape=(p.shape[1], k))
    hits = (p.csr_counts @ short).toarray()  # (M, K) short patches of each row seen
    able = (hits == np.bincount(owner, minlength=k)[None, :]) & ~tally.mask[:, None]
    stand = sp.csc_matrix(able, dtype=np.int32)  # few candidates fit each row
    common = (stand.T @ stand).toarray()  # (K, K) candidates fitting both
    where = np.full(m, -1, dtype=np.int64)
    where[rows] = np.arange(k)
    current = np.array([r for r in dict.fromkeys(order) if tally.mask[r]], dtype=np.int64)
    position = where[current]
    for i, a in enumerate(current):
        if timed_out():
            return None
        later = np.flatnonzero(common[position[i], position[i + 1:]] > 0)
        for j in later:
            b = int(current[i + 1 + j])
            c = _stand_in(tally, int(a), b, able[:, position[i]] & able[:, where[b]])
            if c is not None:
                return int(a), b, c
    return None


def _stand_in(tally: Tally, a: int, b: int, allowed: np.ndarray) -> int | None:
    """The lowest row of ``allowed`` (M,) bool (unselected rows) such that the selection -
    {a, b} + {c} meets every requirement, or None. Exact: with a and b out, a row fits when
    it sees every patch left short and its arrival meets the requirement at each."""
    p = tally.problem
    tally.checkpoint()
    tally.remove(a)
    tally.remove(b)
    try:
        deficit = tally.open_patches(np.union1d(p.row_patches(a), p.row_patches(b)))
        if len(deficit) == 0:
            return None  # both redundant: _remove_redundant handles it
        entries = p.patch_entries(deficit)
        entries = entries[allowed[p.entry_view[entries]]]
        fits = tally.counts_adding(entries) >= p.need[p.entry_patch[entries]]
        good = np.bincount(p.entry_view[entries[fits]], minlength=p.shape[0]) == len(deficit)
        found = np.flatnonzero(good)
        return int(found[0]) if len(found) else None
    finally:
        tally.rollback()

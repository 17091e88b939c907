"""The greedy multi-cover (Algorithm 3): the paper's greedy on plain view counts
(:func:`greedy_multicover`), the same greedy on paired views under the triangulation rule
(:func:`greedy_cover`), and the greedy completion of a partial selection
(:func:`complete_cover`) that the local search repairs with. Arrays and entries as in
:mod:`vpsim.plan.cover`."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from vpsim.core.arrays import concat_ranges
from vpsim.plan.cover import CoverProblem, CoverResult, patch_counts
from vpsim.plan.pairs import PairRule
from vpsim.plan.tally import Tally

START_CREDIT = 0.5  # greedy with the pair rule: a view that can start a pair is half a view
GAIN_EPS = 1e-6  # gains are sums of halves; below this a float sum is zero
PICK_BATCH = 32  # rows asked for their exact gains at once by _pick


def greedy_multicover(visibility: sp.csr_matrix, gamma: int,
                      rule: PairRule | None = None) -> CoverResult:
    """Algorithm 3 on the boolean visibility matrix A (M, N).

    Patches that fewer than ``gamma`` candidates see can never be covered and are dropped first
    (they set delta). Then the viewpoint that sees the most still-uncovered patches is taken,
    until every remaining patch is seen ``gamma`` times (the paper's ``> gamma`` reads as
    ``>= gamma``: a patch needs exactly gamma views). Ties go to the lowest row. Gains are
    updated incrementally, so the whole cover costs O(nnz(A) + n_res M).

    With a triangulation ``rule`` (and gamma >= 2) the same greedy runs on paired views
    (:func:`greedy_cover`).
    """
    if rule is not None and gamma >= 2:
        return greedy_cover(CoverProblem(visibility, gamma, rule))
    csr = sp.csr_matrix(visibility, dtype=bool)
    csc = csr.tocsc()
    m, n = csr.shape
    total = patch_counts(csr)
    coverable = total >= gamma
    need = np.where(coverable, gamma, 0).astype(np.int64)
    gain = np.asarray(csr[:, coverable].sum(axis=1)).ravel().astype(np.int64)
    counts = np.zeros(n, dtype=np.int64)
    taken = np.zeros(m, dtype=bool)
    selected: list[int] = []
    while gain.max(initial=0) > 0:
        best = int(np.argmax(gain))
        selected.append(best)
        taken[best] = True
        gain[best] = 0
        seen = csr.indices[csr.indptr[best]:csr.indptr[best + 1]]
        counts[seen] += 1
        open_patches = seen[need[seen] > 0]
        need[open_patches] -= 1
        for patch in open_patches[need[open_patches] == 0]:
            viewers = csc.indices[csc.indptr[patch]:csc.indptr[patch + 1]]
            gain[viewers] -= 1
        gain[taken] = 0
    return CoverResult(np.array(selected, dtype=np.int64), counts, coverable, gamma)


def _entry_gains(tally: Tally, entries: np.ndarray) -> np.ndarray:
    """Greedy gain (E,) of each of ``entries`` (E,) (at open patches, of unselected rows): the
    requirement count it adds at its patch, up to the need; with the rule, else START_CREDIT
    where it could pair with some candidate.

    While a coverable patch is open some unselected view that can pair there is left (else
    every such view would be selected and the patch met), so its gain is > 0 and the greedy
    never stops early."""
    p = tally.problem
    patch = p.entry_patch[entries]
    need = p.need[patch]
    count = tally.count[patch]
    after = tally.counts_adding(entries, patch)
    gain = (np.minimum(need, after) - np.minimum(need, count)).astype(np.float64)
    if p.paired:
        assert p.has_partner is not None
        gain[(gain == 0) & (count < need) & p.has_partner[entries]] = START_CREDIT
    return gain


def _patch_bounds(tally: Tally, patches: np.ndarray) -> np.ndarray:
    """An upper bound (K,) on any unselected row's gain at each of the open ``patches`` (K,):
    its shortfall, or with the rule START_CREDIT where no view is selected yet (nothing to pair
    with). Plain: exactly 1."""
    p = tally.problem
    if not p.paired:
        return np.ones(len(patches))
    short = (p.need[patches] - tally.count[patches]).astype(np.float64)
    return np.where(tally.fill[patches] > 0, short, START_CREDIT)


def _row_gains(tally: Tally, rows: np.ndarray, is_open: np.ndarray) -> np.ndarray:
    """The greedy gains (K,) of ``rows`` (K,) (unselected): their entries' gains summed over
    the open patches (``is_open`` (N,) bool)."""
    p = tally.problem
    indptr = p.csr.indptr
    entries = p.row_entries[concat_ranges(indptr[rows], indptr[rows + 1])]
    owner = np.repeat(np.arange(len(rows)), np.diff(indptr)[rows])
    keep = is_open[p.entry_patch[entries]]
    entries, owner = entries[keep], owner[keep]
    return np.bincount(owner, weights=_entry_gains(tally, entries), minlength=len(rows))


def greedy_cover(problem: CoverProblem) -> CoverResult:
    """Greedy multi-cover of ``problem`` (Algorithm 3, generalised to the pair rule).

    Without the rule this is :func:`greedy_multicover`. With it, the gain of a view is the
    number of paired views it adds where patches still need them (capped at gamma): it counts
    a patch when it completes a valid pair (2: itself and its partner) or joins a patch that
    already holds a selected partner of it (1). A view that pairs with nothing selected at an
    open patch, but could pair with some candidate there, earns ``START_CREDIT`` (half a
    view), so that the first view of a pair is chosen for what it can start. Ties go to the
    lowest row; gains are updated only on the open patches the chosen view sees.
    """
    if not problem.paired:
        return greedy_multicover(problem.csr, problem.gamma)
    tally = Tally(problem)
    added = complete_cover(tally, np.flatnonzero(problem.need > 0), tally.mask.copy())
    return tally.result(np.array(added, dtype=np.int64))


def complete_cover(tally: Tally, patches: np.ndarray, banned: np.ndarray,
                   noise: np.ndarray | None = None) -> list[int]:
    """Greedily add rows to the selection of ``tally`` until every patch of ``patches`` (K,)
    meets its requirement; returns the rows added in order.

    Gains as in :func:`greedy_cover` (plain: open patches seen). ``banned`` (M,) bool rows
    may not be added (it must include the selection; changed in place: added rows join
    it); ``noise`` (M,) in [0, 0.5) breaks ties (None: lowest row). Patches that the rows
    allowed cannot complete are left open.

    Lazily: every row keeps an upper bound on its gain, the smaller of the sum of
    :func:`_patch_bounds` over the open patches it sees and its last exact gain plus the
    bounds of the patches picks have changed since (a change can raise a gain only up to the
    patch's bound), and its exact gain once asked for, until a pick changes a patch it sees;
    each pick asks rows for their exact gains in descending order of bound only until no bound
    can beat the best (:func:`_pick`), so the pick is the one a full evaluation makes, ties
    included.
    """
    p = tally.problem
    m = p.shape[0]
    extra = np.zeros(m) if noise is None else noise
    is_open = np.zeros(p.shape[1], dtype=bool)
    is_open[tally.open_patches(np.asarray(patches, dtype=np.int64))] = True
    bound_at = np.zeros(p.shape[1])
    opened = np.flatnonzero(is_open)
    bound_at[opened] = _patch_bounds(tally, opened)
    entries = p.patch_entries(opened)
    total = np.bincount(p.entry_view[entries], weights=bound_at[p.entry_patch[entries]],
                        minlength=m)
    bound = total.copy()
    gain = np.full(m, np.nan)  # exact gains asked for; NaN: not known
    added: list[int] = []
    while (best := _pick(tally, bound, gain, banned, extra, is_open)) is not None:
        added.append(best)
        banned[best] = True
        tally.add(best)
        seen = p.row_patches(best)
        seen = seen[is_open[seen]]
        is_open[seen[tally.count[seen] >= p.need[seen]]] = False
        new = np.where(is_open[seen], _patch_bounds(tally, seen), 0.0)
        size = np.diff(p.csc.indptr)[seen]
        views = p.entry_view[p.patch_entries(seen)]
        total += np.bincount(views, weights=np.repeat(new - bound_at[seen], size), minlength=m)
        bound += np.bincount(views, weights=np.repeat(new, size), minlength=m)
        np.minimum(bound, total, out=bound)
        bound_at[seen] = new
        gain[views] = np.nan
    return added


def _pick(tally: Tally, bound: np.ndarray, gain: np.ndarray, banned: np.ndarray,
          extra: np.ndarray, is_open: np.ndarray) -> int | None:
    """The row with the largest positive gain + extra among those not banned (ties: lowest
    row), or None when no row gains anything. ``bound`` (M,) bounds each row's gain from
    above; ``gain`` (M,) holds exact gains (NaN: unknown); both get the exact gains asked
    for here."""
    hope = np.where(banned | (bound < GAIN_EPS), -np.inf, bound + extra)
    order = np.lexsort((np.arange(len(hope)), -hope))
    order = order[np.isfinite(hope[order])]
    best, best_score = None, -np.inf
    for lo in range(0, len(order), PICK_BATCH):
        first = order[lo]
        if hope[first] < best_score or (hope[first] == best_score and first > best):
            break  # no row from here on can beat (or tie below) the best
        rows = order[lo:lo + PICK_BATCH]
        unknown = rows[np.isnan(gain[rows])]
        if len(unknown):
            gain[unknown] = bound[unknown] = _row_gains(tally, unknown, is_open)
        score = np.where(gain[rows] < GAIN_EPS, -np.inf, gain[rows] + extra[rows])
        top = score.max()
        if top > best_score or (top == best_score and top > -np.inf
                                and rows[score == top].min() < best):
            best_score, best = top, int(rows[score == top].min())
    return best

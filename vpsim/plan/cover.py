"""Set multi-cover (Section III-C.2, Eq. 6, Algorithm 3): choose viewpoints so that every
coverable patch is seen by at least gamma of them.

Beyond the paper's greedy (Algorithm 3, :func:`greedy_multicover`):

* :func:`improve_cover`: a deterministic, time-bounded local search after the greedy: drop
  redundant views, then replace two views by one wherever one candidate can stand in for both.
* :func:`ilp_multicover`: the multi-cover as an exact integer program solved by HiGHS
  (highspy), warm-started with the greedy (+ improved) cover, with its LP-relaxation bound.
* :class:`PairRule`: the triangulation-angle requirement of structure from motion. With it (and
  gamma >= 2) a view counts for a patch only if it is *paired* there: another selected view of
  the patch sees it along a ray (patch centroid -> camera centre) at an angle within
  [lo, hi] of its own. A patch meets the requirement when at least gamma of the selected
  views that see it are paired (:data:`TRIANGULATION_REQUIREMENT`); for gamma = 2 that is
  exactly "the selected views of the patch hold a valid pair". Both solvers honour it.

The greedy, the completions and the local search keep the selection's requirement counts in
a :class:`Tally` that rows join and leave incrementally (the pairs a row makes with the selected
views of its patches), and recompute gains only at patches whose requirement is still open:
they loop in Python over their moves only, never over patches or candidates.

Arrays: the visibility matrix A (M, N) is boolean CSR, M candidate viewpoints by N patches.
"Entries" are A's nonzeros in CSC order (patch by patch, views ascending), shape (nnz,).
A *requirement count* (N,) is what a patch's requirement is judged on: the number of selected
views that see it, or with the pair rule the number of those that are paired.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from vpsim.core.arrays import concat_ranges
from vpsim.core.native import native_output_to

log = logging.getLogger(__name__)

VIEWS_REQUIREMENT = "at least gamma selected viewpoints see the patch"
TRIANGULATION_REQUIREMENT = (
    "at least gamma of the selected viewpoints that see the patch are paired: each has another "
    "selected viewpoint of the patch whose ray (patch centroid -> camera centre) makes an angle "
    "within [lo, hi] with its own (gamma = 2: the patch has a valid pair)")
COVERABLE_DEFINITION = ("patches whose requirement all of the plan's candidates together meet "
                        "(seen by >= gamma candidates; with the triangulation rule, >= gamma "
                        "paired candidates)")
START_CREDIT = 0.5  # greedy with the pair rule: a view that can start a pair is half a view
GAIN_EPS = 1e-6  # gains are sums of halves; below this a float sum is zero
PAIR_CHUNK = 4_000_000  # entry pairs handled at once (memory: ~100 bytes each)
PROBES = 64  # rays each ray is first screened against for a partner
SCREEN_MARGIN = 1e-6  # of a cosine: far above a float32 product's rounding of unit rays
ILP_PAIR_BUDGET = 500_000  # pair rule: sum_p n_p^2 of the ILP's pool (statue: ~60 views,
#                            solved in ~10 s; 90 views did not close in 60 s)


@dataclass(frozen=True)
class CoverResult:
    """Outcome of a cover: selected viewpoint rows in selection order, per-patch requirement
    counts (N,) among the selected viewpoints, and which patches were coverable (N,) at all.

    ``requirement`` is "views" (counts are views seeing the patch) or "triangulation" (counts
    are paired views, :data:`TRIANGULATION_REQUIREMENT`); ``views`` (N,) the plain view counts
    when they differ from ``counts`` (None: same as counts).
    """

    selected: np.ndarray
    counts: np.ndarray
    coverable: np.ndarray
    gamma: int
    requirement: str = "views"
    views: np.ndarray | None = None

    @property
    def coverage(self) -> float:
        """delta: the share of all patches meeting the requirement (count >= gamma)."""
        return float(np.mean(self.counts >= self.gamma)) if len(self.counts) else 0.0

    @property
    def view_counts(self) -> np.ndarray:
        """(N,) how many selected viewpoints see each patch."""
        return self.counts if self.views is None else self.views


def patch_counts(visibility: sp.csr_matrix, rows: np.ndarray | None = None) -> np.ndarray:
    """How many of the viewpoints ``rows`` (all when None) see each patch: (N,) int."""
    matrix = visibility if rows is None else visibility[np.asarray(rows, dtype=np.int64)]
    return np.asarray(matrix.sum(axis=0)).ravel().astype(np.int64)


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


# -- the triangulation rule -------------------------------------------------------------------

@dataclass(frozen=True)
class PairRule:
    """The triangulation-angle rule for one visibility matrix A (M, N).

    ``rays`` (nnz, 3) float32: unit ray from the patch centroid to the camera centre for every
    entry of A (CSC order); two views of a patch form a valid pair when their rays make an
    angle within [``lo_rad``, ``hi_rad``].
    """

    rays: np.ndarray
    lo_rad: float
    hi_rad: float

    @classmethod
    def from_geometry(cls, visibility: sp.spmatrix, positions: np.ndarray,
                      centroids: np.ndarray, angle_deg: tuple[float, float]) -> PairRule:
        """The rule for camera ``positions`` (M, 3) m, patch ``centroids`` (N, 3) m and the
        angle range ``angle_deg`` (lo, hi) in degrees."""
        csc = sp.csc_matrix(visibility, dtype=bool)
        csc.sort_indices()
        patch = np.repeat(np.arange(csc.shape[1]), np.diff(csc.indptr))
        rays = (np.asarray(positions, dtype=np.float64).take(csc.indices, axis=0)
                - np.asarray(centroids, dtype=np.float64).take(patch, axis=0))
        length = np.sqrt(np.einsum("ij,ij->i", rays, rays))[:, None]
        rays = (rays / np.where(length > 0, length, 1.0)).astype(np.float32)
        lo, hi = (float(np.radians(a)) for a in angle_deg)
        return cls(rays, lo, hi)

    @property
    def cos_range(self) -> tuple[float, float]:
        """(cos hi, cos lo): a pair is valid when the rays' dot product lies within."""
        return float(np.cos(self.hi_rad)), float(np.cos(self.lo_rad))

    def valid(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether entries ``a`` (K,) and ``b`` (K,) (same patch) form a valid pair, (K,)."""
        return self.accepts(self.rays.take(a, axis=0), self.rays.take(b, axis=0))

    def accepts(self, ray_a: np.ndarray, ray_b: np.ndarray) -> np.ndarray:
        """Whether rays ``ray_a`` (K, 3) and ``ray_b`` (K, 3) (rows of ``rays``) make a valid
        angle, (K,). Symmetric to the last bit (products commute; the sum runs over x, y, z
        in order), so a pair tested from either side gets the same answer."""
        lo, hi = self.cos_range
        dot = np.einsum("ij,ij->i", ray_a, ray_b)
        return (dot >= lo) & (dot <= hi)


class CoverProblem:
    """One multi-cover instance: visibility A (M, N), gamma, and an optional pair rule.

    The rule applies to the requirement only for gamma >= 2 (``paired``); it is kept either
    way, so that the view graph can use its angles. Attributes (entries in CSC order):
    ``entry_view`` (nnz,) and ``entry_patch`` (nnz,) the row and column of each entry;
    ``row_entries`` (nnz,) the entries of each row in CSR order (row r: ``csr.indptr[r]`` ..);
    ``capacity`` (N,) the requirement count with every candidate selected; ``coverable`` (N,)
    capacity >= gamma; ``need`` (N,) gamma where coverable, else 0; ``has_partner`` (nnz,)
    (pair rule only) whether the entry has a valid partner among all candidates.
    """

    def __init__(self, visibility: sp.spmatrix, gamma: int, rule: PairRule | None = None
                 ) -> None:
        self.csr = sp.csr_matrix(visibility, dtype=bool)
        self.csr.sort_indices()
        self.csc = self.csr.tocsc()
        self.csc.sort_indices()
        self.gamma = int(gamma)
        self.rule = rule
        self.paired = rule is not None and self.gamma >= 2
        m, n = self.csr.shape
        self.shape = (m, n)
        self.entry_view = self.csc.indices.astype(np.int64)
        self.entry_patch = np.repeat(np.arange(n), np.diff(self.csc.indptr))
        position = sp.csc_matrix((np.arange(self.csc.nnz, dtype=np.int64) + 1,
                                  self.csc.indices, self.csc.indptr), shape=(m, n)).tocsr()
        position.sort_indices()
        self.row_entries = position.data - 1
        if rule is not None and len(rule.rays) != self.csc.nnz:
            raise ValueError(f"pair rule has {len(rule.rays)} rays for {self.csc.nnz} entries")
        if self.paired:
            self.has_partner = self._all_partners()
            self.capacity = np.bincount(self.entry_patch[self.has_partner], minlength=n)
        else:
            self.has_partner = None
            self.capacity = np.diff(self.csc.indptr).astype(np.int64)
        self.coverable = self.capacity >= self.gamma
        self.need = np.where(self.coverable, self.gamma, 0).astype(np.int64)

    @property
    def requirement(self) -> str:
        return "triangulation" if self.paired else "views"

    def row_patches(self, row: int) -> np.ndarray:
        """The patches (K,) that ``row`` sees, ascending."""
        return self.csr.indices[self.csr.indptr[row]:self.csr.indptr[row + 1]]

    def own_entries(self, row: int) -> np.ndarray:
        """The entries (K,) of ``row``, in the order of :meth:`row_patches`."""
        return self.row_entries[self.csr.indptr[row]:self.csr.indptr[row + 1]]

    @functools.cached_property
    def csr_counts(self) -> sp.csr_matrix:
        """A (M, N) as int32, for products that count."""
        return self.csr.astype(np.int32)

    def patch_entries(self, patches: np.ndarray) -> np.ndarray:
        """The entries (CSC positions) of ``patches`` (K,), grouped by patch in that order."""
        patches = np.asarray(patches, dtype=np.int64)
        return concat_ranges(self.csc.indptr[patches], self.csc.indptr[patches + 1])

    def _all_partners(self) -> np.ndarray:
        """(nnz,) whether each entry has a valid partner among all candidates seeing its patch.

        Per patch, the rays are first screened against up to ``PROBES`` of them spread over
        the patch's views, by a product whose rounding cannot decide (a find must lie inside
        the range by a margin; so a ray never finds itself, its cosine being 1 within
        rounding); most find a partner there, and only the rest are tested against all views
        of their patch with :meth:`PairRule.valid`.
        """
        rule = self.rule
        assert rule is not None
        lo, hi = rule.cos_range
        lo, hi = lo + SCREEN_MARGIN, hi - SCREEN_MARGIN
        indptr = self.csc.indptr
        sizes = np.diff(indptr)
        out = np.zeros(self.csc.nnz, dtype=bool)
        for p in np.flatnonzero(sizes >= 2):
            a, b = int(indptr[p]), int(indptr[p + 1])
            block = rule.rays[a:b]
            gram = block @ block[::max(1, (b - a) // PROBES)].T
            out[a:b] = ((gram >= lo) & (gram <= hi)).any(axis=1)
        rest = np.flatnonzero(~out & (sizes[self.entry_patch] >= 2))
        for a, _ in self.pairs_with(rest, np.arange(self.csc.nnz)):
            out[rest[a]] = True
        return out

    def pairs_with(self, entries: np.ndarray, others: np.ndarray, chunk: int = PAIR_CHUNK):
        """Yield index arrays (a, b), positions in ``entries`` (E,) and in ``others`` (S,)
        (ascending, so grouped by patch), of the entry pairs at one patch, of two different
        views, that the pair rule accepts (every such pair without a rule); chunked so that
        about ``chunk`` pairs are tested at once."""
        patch = self.entry_patch[entries]
        patch_other = self.entry_patch[others]
        start = np.searchsorted(patch_other, patch, side="left")
        fill = np.searchsorted(patch_other, patch, side="right") - start
        ends = np.cumsum(fill)
        if len(ends) == 0 or ends[-1] == 0:
            return
        cuts = np.searchsorted(ends, np.arange(chunk, int(ends[-1]), chunk), side="right")
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(entries)], strict=True):
            count = fill[lo:hi]
            total = int(count.sum())
            if total == 0:
                continue
            a = np.repeat(np.arange(lo, hi), count)
            b = np.repeat(start[lo:hi] - (np.cumsum(count) - count), count) + np.arange(total)
            ea, eb = entries[a], others[b]
            ok = ea != eb
            if self.rule is not None:
                ok &= self.rule.valid(ea, eb)
            yield a[ok], b[ok]

    # -- requirement counts ---------------------------------------------------------------
    def selected_entries(self, mask: np.ndarray, patches: np.ndarray | None = None
                         ) -> np.ndarray:
        """The entries (sorted, so grouped by patch) of the rows selected in ``mask`` (M,)
        bool, only at ``patches`` (K,) when given. Costs the selected rows' lengths."""
        rows = np.flatnonzero(mask)
        indptr = self.csr.indptr
        entries = self.row_entries[concat_ranges(indptr[rows], indptr[rows + 1])]
        if patches is not None:
            keep = np.zeros(self.shape[1], dtype=bool)
            keep[patches] = True
            entries = entries[keep[self.entry_patch[entries]]]
        return np.sort(entries)

    def counts(self, rows: np.ndarray) -> np.ndarray:
        """(N,) requirement counts of the selection ``rows``."""
        mask = np.zeros(self.shape[0], dtype=bool)
        mask[np.asarray(rows, dtype=np.int64)] = True
        return self._counts_of(self.selected_entries(mask), self.shape[1])

    def view_counts(self, rows: np.ndarray) -> np.ndarray:
        """(N,) how many of ``rows`` see each patch."""
        return patch_counts(self.csr, rows)

    def counts_at(self, mask: np.ndarray, patches: np.ndarray) -> np.ndarray:
        """Requirement counts (K,) at ``patches`` (K,) of the selection ``mask`` (M,) bool."""
        patches = np.asarray(patches, dtype=np.int64)
        entries = self.selected_entries(mask, patches)
        return self._counts_of(entries, self.shape[1])[patches]

    def _counts_of(self, entries: np.ndarray, n: int) -> np.ndarray:
        if not self.paired:
            return np.bincount(self.entry_patch[entries], minlength=n).astype(np.int64)
        flags = self.paired_flags(entries)
        return np.bincount(self.entry_patch[entries[flags]], minlength=n).astype(np.int64)

    def paired_flags(self, entries: np.ndarray) -> np.ndarray:
        """For selected ``entries`` (E,) ascending: whether each has a valid partner among
        the entries of its own patch, (E,) bool."""
        assert self.rule is not None
        flags = np.zeros(len(entries), dtype=bool)
        for a, _ in self.pairs_with(entries, entries):
            flags[a] = True
        return flags

    def feasible(self, rows: np.ndarray) -> bool:
        """Whether the selection ``rows`` meets every coverable patch's requirement."""
        return bool(np.all(self.counts(rows) >= self.need))

    def result(self, rows: np.ndarray) -> CoverResult:
        """The CoverResult of the selection ``rows`` (kept in the given order)."""
        rows = np.asarray(rows, dtype=np.int64)
        counts = self.counts(rows)
        views = self.view_counts(rows) if self.paired else None
        return CoverResult(rows, counts, self.coverable, self.gamma, self.requirement, views)


# -- the selection state: requirement counts kept incrementally ------------------------------

class Tally:
    """Requirement counts of a selection of rows of one :class:`CoverProblem`, kept exactly as
    rows join (:meth:`add`) and leave (:meth:`remove`): each costs the pairs the row makes
    with the selected views of its patches, not a recount. Between :meth:`checkpoint` and
    :meth:`rollback` the moves are logged with their pairs and undone exactly (last first).

    ``mask`` (M,) bool the selection; ``count`` (N,) int64 its requirement counts at the
    coverable patches (0 elsewhere). With the pair rule, ``table`` (N, W) holds each coverable
    patch's selected entries in its first ``fill`` (N,) slots (-1 after), ``table_rays``
    (N, W, 3) their rays (read in slot order, not gathered from all rays), and for the
    selected entries (nnz,) ``partners`` (int32) counts their selected valid partners and
    ``partner_sum`` (int64) sums those partners' entries (the partner's entry where
    ``partners`` is 1); both are 0 at unselected entries.
    """

    def __init__(self, problem: CoverProblem, rows: np.ndarray | None = None) -> None:
        self.problem = problem
        m, n = problem.shape
        nnz = problem.csc.nnz
        self.mask = np.zeros(m, dtype=bool)
        self.count = np.zeros(n, dtype=np.int64)
        paired = nnz if problem.paired else 0
        self.table = np.full((n if problem.paired else 0, 8), -1, dtype=np.int64)
        self.table_rays = np.zeros((*self.table.shape, 3), dtype=np.float32)
        self.fill = np.zeros(n, dtype=np.int64)
        self.partners = np.zeros(paired, dtype=np.int32)
        self.partner_sum = np.zeros(paired, dtype=np.int64)
        self._position = np.zeros(paired, dtype=np.int64)  # scratch of removal_shortfall
        self._log: list[tuple[int, bool, tuple | None]] | None = None
        for row in [] if rows is None else np.asarray(rows, dtype=np.int64).tolist():
            self.add(row)

    @property
    def size(self) -> int:
        return int(self.mask.sum())

    def checkpoint(self) -> None:
        """Start logging moves, to :meth:`rollback` them (or :meth:`commit`)."""
        assert self._log is None, "checkpoints do not nest"
        self._log = []

    def commit(self) -> None:
        """Keep the moves since the checkpoint."""
        self._log = None

    def rollback(self) -> None:
        """Undo the moves since the checkpoint, last first, with the pairs they made."""
        log, self._log = self._log, None
        assert log is not None
        for row, added, pairs in reversed(log):
            if added:
                self.remove(row, pairs)
            else:
                self.add(row, pairs)

    def _row(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """The coverable patches (K,) ``row`` sees and its entries there (K,)."""
        p = self.problem
        patches, own = p.row_patches(row), p.own_entries(row)
        keep = p.need[patches] > 0
        return patches[keep], own[keep]

    def _pairs_with(self, entries: np.ndarray, patch: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """The valid pairs of ``entries`` (E,) (at patches ``patch`` (E,) when known) with
        the other selected entries at their patches: (position in entries, selected entry),
        both (P,)."""
        p = self.problem
        assert p.rule is not None
        patch = p.entry_patch[entries] if patch is None else patch
        fill = self.fill[patch]
        total = int(fill.sum())
        if total == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        slot = (np.repeat(patch * self.table.shape[1] - (np.cumsum(fill) - fill), fill)
                + np.arange(total))
        other = self.table.take(slot)
        ok = p.rule.accepts(np.repeat(p.rule.rays.take(entries, axis=0), fill, axis=0),
                            self.table_rays.reshape(-1, 3).take(slot, axis=0))
        ok &= np.repeat(entries, fill) != other
        where = np.repeat(np.arange(len(entries)), fill)
        return where[ok], other[ok]

    def add(self, row: int, pairs: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Select ``row`` (not selected yet); ``pairs``: its :meth:`_pairs_with` when known."""
        p = self.problem
        self.mask[row] = True
        patches, own = self._row(row)
        if not p.paired:
            self.count[patches] += 1
        elif len(patches):
            where, other = self._pairs_with(own) if pairs is None else pairs
            pairs = (where, other)
            newly = other[self.partners[other] == 0]  # selected views the row pairs up
            self.partners[other] += 1
            self.partner_sum[other] += own[where]
            np.add.at(self.count, p.entry_patch[newly], 1)
            self.partners[own] = np.bincount(where, minlength=len(own))
            np.add.at(self.partner_sum, own[where], other)
            self.count[patches] += self.partners[own] > 0
            slot = self.fill[patches]
            width = self.table.shape[1]
            if len(slot) and slot.max() >= width:
                self.table = np.pad(self.table, ((0, 0), (0, width)), constant_values=-1)
                self.table_rays = np.pad(self.table_rays, ((0, 0), (0, width), (0, 0)))
            self.table[patches, slot] = own
            self.table_rays[patches, slot] = p.rule.rays[own]
            self.fill[patches] += 1
        if self._log is not None:
            self._log.append((row, True, pairs))

    def remove(self, row: int, pairs: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Deselect ``row`` (selected); ``pairs``: as for :meth:`add`."""
        p = self.problem
        self.mask[row] = False
        patches, own = self._row(row)
        if not p.paired:
            self.count[patches] -= 1
        elif len(patches):
            width = int(self.fill[patches].max())
            slot = np.argmax(self.table[patches, :width] == own[:, None], axis=1)
            last = self.fill[patches] - 1
            self.table[patches, slot] = self.table[patches, last]
            self.table_rays[patches, slot] = self.table_rays[patches, last]
            self.table[patches, last] = -1
            self.fill[patches] -= 1
            self.count[patches] -= self.partners[own] > 0
            self.partners[own] = 0
            self.partner_sum[own] = 0
            pairs = self._pairs_with(own) if pairs is None else pairs
            where, other = pairs
            self.partners[other] -= 1
            self.partner_sum[other] -= own[where]
            lost = other[self.partners[other] == 0]  # selected views left without a partner
            np.subtract.at(self.count, p.entry_patch[lost], 1)
        if self._log is not None:
            self._log.append((row, False, pairs))

    def result(self, rows: np.ndarray) -> CoverResult:
        """The CoverResult of the selection, whose rows are ``rows`` (K,) in this order; the
        counts outside the coverable patches are counted afresh."""
        p = self.problem
        counts = self.count.copy()
        rest = np.flatnonzero(p.need == 0)
        counts[rest] = p.counts_at(self.mask, rest)
        views = p.view_counts(rows) if p.paired else None
        return CoverResult(rows, counts, p.coverable, p.gamma, p.requirement, views)

    def open_patches(self, patches: np.ndarray) -> np.ndarray:
        """The coverable ones of ``patches`` (K,) whose requirement is not met yet."""
        need = self.problem.need[patches]
        return patches[(need > 0) & (self.count[patches] < need)]

    def removal_shortfall(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where each selected row, removed alone, would leave a requirement unmet: the rows
        (K,) ascending, and the patches (D,) with the position in rows (D,) of the row whose
        removal leaves them short."""
        p = self.problem
        rows = np.flatnonzero(self.mask)
        indptr = p.csr.indptr
        entries = p.row_entries[concat_ranges(indptr[rows], indptr[rows + 1])]
        owner = np.repeat(np.arange(len(rows)), np.diff(indptr)[rows])
        patch = p.entry_patch[entries]
        if p.paired:
            partners = self.partners[entries]
            loss = (partners > 0).astype(np.int64)  # the row's own paired view
            sole = entries[partners == 1]  # views paired only by one other: lost with it
            self._position[entries] = np.arange(len(entries))
            loss += np.bincount(self._position[self.partner_sum[sole]], minlength=len(entries))
        else:
            loss = 1
        need = p.need[patch]
        short = (need > 0) & (self.count[patch] - loss < need)
        return rows, patch[short], owner[short]

    def redundant(self) -> tuple[np.ndarray, np.ndarray]:
        """The selection's rows (K,) ascending and whether each could leave it alone with
        every requirement still met (K,) bool."""
        rows, _, owner = self.removal_shortfall()
        return rows, np.bincount(owner, minlength=len(rows)) == 0

    def counts_adding(self, entries: np.ndarray, patch: np.ndarray | None = None
                      ) -> np.ndarray:
        """For entries (E,) (at patches ``patch`` (E,) when known): the requirement count of
        each entry's patch were its row added (E,) int64 (with the rule: the row itself when
        it has a selected partner, plus the unpaired selected views it pairs up); meaningful
        for unselected rows."""
        p = self.problem
        patch = p.entry_patch[entries] if patch is None else patch
        count = self.count[patch]
        if not p.paired:
            return count + 1
        where, other = self._pairs_with(entries, patch)
        partners = np.bincount(where, minlength=len(entries))
        unpaired = np.bincount(where[self.partners[other] == 0], minlength=len(entries))
        return count + (partners > 0) + unpaired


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


# -- greedy with the pair rule, and greedy completion ----------------------------------------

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


PICK_BATCH = 32  # rows asked for their exact gains at once by _pick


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


# -- improvement: redundant views, two-for-one swaps, destroy and repair -----------------------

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
            return None  # both redundant: remove_redundant handles it
        entries = p.patch_entries(deficit)
        entries = entries[allowed[p.entry_view[entries]]]
        fits = tally.counts_adding(entries) >= p.need[p.entry_patch[entries]]
        good = np.bincount(p.entry_view[entries[fits]], minlength=p.shape[0]) == len(deficit)
        found = np.flatnonzero(good)
        return int(found[0]) if len(found) else None
    finally:
        tally.rollback()


# -- exact: the integer program ---------------------------------------------------------------

@dataclass
class IlpResult:
    """What :func:`ilp_multicover` found: the selection (K,) rows and the solver's record."""

    selected: np.ndarray
    status: str
    count: int
    mip_gap: float | None
    lp_bound: float | None
    dual_bound: float | None
    time_s: float
    model: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"status": self.status, "count": self.count, "mip_gap": _num(self.mip_gap),
                "lp_bound": _num(self.lp_bound), "dual_bound": _num(self.dual_bound),
                "time_s": round(self.time_s, 3), "model": self.model}


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def ilp_multicover(problem: CoverProblem, warm: np.ndarray, time_limit_s: float = 60.0,
                   seed: int = 0, pool_size: int | None = None,
                   threads: int | None = None, prefer: np.ndarray | None = None) -> IlpResult:
    """The set multi-cover as an integer program, solved with HiGHS, warm-started with the
    feasible cover ``warm`` (K,) rows.

    Without the pair rule: binary x_v per candidate, for each coverable patch p
    sum_{v sees p} x_v >= gamma (patches fewer than gamma candidates see are dropped, as the
    greedy drops them), minimise sum x. With the rule (gamma >= 2), for each coverable patch p
    and each candidate i seeing p that has a valid partner there, a continuous z_pi in [0, 1]
    with z_pi <= x_i and z_pi <= sum_{j in partners_p(i)} x_j, and sum_i z_pi >= gamma. For
    binary x, z_pi > 0 forces x_i = 1 and a selected partner, so at least gamma views of p
    are paired; conversely setting z_pi = 1 for the paired views of a feasible cover
    satisfies the rows: the model is exact. Its size is sum_p |partners| nonzeros, quadratic
    in the views per patch (about 10^8 on the statue), so with the rule the model is built on
    a candidate *pool*: the warm start plus the candidates with the largest LP-relaxation
    values of the plain model, ``pool_size`` in all (None: every candidate). The LP
    relaxation of the plain model over all candidates stays a valid lower bound (the rule
    only adds rows); with the rule its rows count only views that can pair at the patch
    (a view without a valid partner there never counts), which tightens it.
    The pool is the warm start, then the rows of ``prefer`` (e.g. every view the local search
    held), then the rest by plain LP value; ``pool_size`` None sizes it so that the pairs
    it can hold (sum over patches of views squared) stay within ``ILP_PAIR_BUDGET``.

    ``time_limit_s`` bounds the whole call (LP relaxations included). Returns the best cover
    found (the warm start when HiGHS finds nothing better or returns an infeasible one).
    """
    import highspy

    start = time.perf_counter()
    deadline = start + time_limit_s
    warm = np.asarray(warm, dtype=np.int64)
    cover_rows = np.flatnonzero(problem.coverable)
    m = problem.shape[0]
    model: dict = {"requirement": problem.requirement}
    if len(cover_rows) == 0:
        return IlpResult(np.zeros(0, dtype=np.int64), "optimal", 0, 0.0, 0.0, 0.0,
                         time.perf_counter() - start, model)
    plain = problem.csc[:, cover_rows].T.tocsc().astype(np.float64)  # patches x views
    if problem.paired:  # only views that can pair at a patch can count there: still a
        assert problem.has_partner is not None  # relaxation, and a tighter one
        pairable = sp.csc_matrix((problem.has_partner.astype(np.float64),
                                  problem.csc.indices, problem.csc.indptr), problem.shape)
        pairable.eliminate_zeros()
        plain = pairable[:, cover_rows].T.tocsc()
    plain_lp, x_lp = _solve(highspy, _plain_model(highspy, plain, problem.need[cover_rows]),
                            None, deadline - time.perf_counter(), seed, threads, integer=False)
    lp_all = plain_lp.get("objective")
    model["plain_lp_bound"] = _num(lp_all)
    if not problem.paired:
        lp = _plain_model(highspy, plain, problem.need[cover_rows], integer=True)
        x0 = np.zeros(m)
        x0[warm] = 1.0
        model.update(n_vars=m, n_rows=len(cover_rows), nnz=int(plain.nnz), pool=None,
                     scope="all candidates")
        info, x = _solve(highspy, lp, x0, deadline - time.perf_counter(), seed, threads,
                         integer=True)
        chosen = np.flatnonzero(x > 0.5) if x is not None else warm
        lp_bound = lp_all
    else:
        pool = _pool(problem, warm, x_lp, pool_size, prefer)
        lp, x0, sizes = _pair_model(highspy, problem, pool, warm)
        model.update(pool=len(pool), scope=f"a pool of {len(pool)} candidates", **sizes)
        relaxed = _copy_lp(highspy, lp, integer=False)
        relax_info, _ = _solve(highspy, relaxed, None, deadline - time.perf_counter(), seed,
                               threads, integer=False)
        lp_bound = relax_info.get("objective")
        model["pool_lp_bound"] = _num(lp_bound)
        info, x = _solve(highspy, lp, x0, deadline - time.perf_counter(), seed, threads,
                         integer=True)
        chosen = pool[np.flatnonzero(x[:len(pool)] > 0.5)] if x is not None else warm
    if not problem.feasible(chosen) or len(chosen) > len(warm):
        if not problem.feasible(chosen):
            log.warning("the ILP returned an infeasible cover; keeping the warm start")
        chosen = warm
    chosen = np.sort(chosen)
    status = info.get("status", "not solved")
    dual = info.get("dual_bound")
    gap = (len(chosen) - dual) / len(chosen) if dual is not None and len(chosen) else None
    if status == "optimal" and gap is not None and gap > 1e-6 and len(chosen) > round(dual):
        status = "time limit"  # the warm start was kept: HiGHS's optimum was not read back
    return IlpResult(chosen, status, len(chosen), gap if gap is None else max(gap, 0.0),
                     lp_bound, dual, time.perf_counter() - start, model)


def _plain_model(highspy, plain: sp.csc_matrix, need: np.ndarray, integer: bool = False):
    """Rows: sum_{v sees p} x_v >= need_p for the coverable patches; ``plain`` (P, M)."""
    rows, cols = plain.shape
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = cols, rows
    lp.col_cost_ = np.ones(cols)
    lp.col_lower_ = np.zeros(cols)
    lp.col_upper_ = np.ones(cols)
    lp.row_lower_ = need.astype(np.float64)
    lp.row_upper_ = np.full(rows, highspy.kHighsInf)
    _set_matrix(highspy, lp, plain)
    if integer:
        lp.integrality_ = [highspy.HighsVarType.kInteger] * cols
    return lp


def _set_matrix(highspy, lp, matrix: sp.csc_matrix) -> None:
    matrix = sp.csc_matrix(matrix)
    matrix.sort_indices()
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = matrix.shape[1], matrix.shape[0]
    lp.a_matrix_.start_ = matrix.indptr.astype(np.int32)
    lp.a_matrix_.index_ = matrix.indices.astype(np.int32)
    lp.a_matrix_.value_ = matrix.data.astype(np.float64)


def _copy_lp(highspy, lp, integer: bool):
    out = highspy.HighsLp()
    out.num_col_, out.num_row_ = lp.num_col_, lp.num_row_
    out.col_cost_, out.col_lower_, out.col_upper_ = lp.col_cost_, lp.col_lower_, lp.col_upper_
    out.row_lower_, out.row_upper_ = lp.row_lower_, lp.row_upper_
    out.a_matrix_ = lp.a_matrix_
    if integer:
        out.integrality_ = lp.integrality_
    return out


def _pool(problem: CoverProblem, warm: np.ndarray, x_lp: np.ndarray | None,
          pool_size: int | None, prefer: np.ndarray | None = None) -> np.ndarray:
    """The ILP's candidates with the pair rule (sorted rows): the warm start, then ``prefer``
    and then the other rows, each by descending plain LP value, then patches seen (ties:
    lowest row); ``pool_size`` of them, or (None) as many as keep sum_p n_p^2 (n_p: pool
    views seeing patch p) within ``ILP_PAIR_BUDGET``, and never fewer than the warm start."""
    m = problem.shape[0]
    value = np.zeros(m) if x_lp is None else np.asarray(x_lp, dtype=np.float64)
    seen = np.diff(problem.csr.indptr)
    favoured = np.zeros(m, dtype=bool)
    if prefer is not None:
        favoured[np.asarray(prefer, dtype=np.int64)] = True
    rank = np.lexsort((np.arange(m), -seen, -value, ~favoured))
    ranked = list(dict.fromkeys([*np.asarray(warm).tolist(), *rank.tolist()]))
    if pool_size is not None:
        return np.sort(np.array(ranked[:max(pool_size, len(warm))], dtype=np.int64))
    n_p = np.zeros(problem.shape[1], dtype=np.int64)
    total = 0
    chosen: list[int] = []
    for i, row in enumerate(ranked):
        patches = problem.row_patches(row)
        grow = int((2 * n_p[patches] + 1).sum())
        if i >= len(warm) and total + grow > ILP_PAIR_BUDGET:
            break
        n_p[patches] += 1
        total += grow
        chosen.append(row)
    return np.sort(np.array(chosen, dtype=np.int64))


def _pair_model(highspy, problem: CoverProblem, pool: np.ndarray, warm: np.ndarray):
    """The pair-rule model on the candidate rows ``pool`` (P,). Columns: x (P) then z (Z);
    rows: sum_i z_pi >= need_p (coverable patches), z_pi - x_i <= 0, z_pi - sum x_j <= 0."""
    assert problem.rule is not None
    m, n = problem.shape
    in_pool = np.zeros(m, dtype=bool)
    in_pool[pool] = True
    column = np.full(m, -1, dtype=np.int64)
    column[pool] = np.arange(len(pool))
    entries = np.flatnonzero(in_pool[problem.entry_view] & (problem.need[problem.entry_patch] > 0))
    pa: list[np.ndarray] = []
    pb: list[np.ndarray] = []
    for a, b in problem.pairs_with(entries, entries):
        pa.append(a)
        pb.append(b)
    a = np.concatenate(pa) if pa else np.zeros(0, dtype=np.int64)
    b = np.concatenate(pb) if pb else np.zeros(0, dtype=np.int64)
    with_partner = np.unique(a)
    z_of = np.full(len(entries), -1, dtype=np.int64)
    z_of[with_partner] = np.arange(len(with_partner))
    nz = len(with_partner)
    keep = z_of[a] >= 0
    a, b = a[keep], b[keep]
    cover_patches = np.flatnonzero(problem.need > 0)
    row_of_patch = np.full(n, -1, dtype=np.int64)
    row_of_patch[cover_patches] = np.arange(len(cover_patches))
    n_cover = len(cover_patches)
    z_cols = len(pool) + np.arange(nz)
    z_entries = entries[with_partner]
    # rows: [0, n_cover) patch rows; then nz rows z - x_i; then nz rows z - sum partners
    r1 = np.concatenate([row_of_patch[problem.entry_patch[z_entries]],
                         n_cover + np.arange(nz), n_cover + np.arange(nz),
                         n_cover + nz + np.arange(nz),
                         n_cover + nz + z_of[a]])
    c1 = np.concatenate([z_cols, z_cols, column[problem.entry_view[z_entries]], z_cols,
                         column[problem.entry_view[entries[b]]]])
    v1 = np.concatenate([np.ones(nz), np.ones(nz), -np.ones(nz), np.ones(nz),
                         -np.ones(len(b))])
    rows = n_cover + 2 * nz
    cols = len(pool) + nz
    matrix = sp.csc_matrix((v1, (r1, c1)), shape=(rows, cols))
    matrix.sum_duplicates()
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = cols, rows
    lp.col_cost_ = np.r_[np.ones(len(pool)), np.zeros(nz)]
    lp.col_lower_ = np.zeros(cols)
    lp.col_upper_ = np.ones(cols)
    lp.row_lower_ = np.r_[problem.need[cover_patches].astype(np.float64),
                          np.full(2 * nz, -highspy.kHighsInf)]
    lp.row_upper_ = np.r_[np.full(n_cover, highspy.kHighsInf), np.zeros(2 * nz)]
    _set_matrix(highspy, lp, matrix)
    lp.integrality_ = ([highspy.HighsVarType.kInteger] * len(pool)
                       + [highspy.HighsVarType.kContinuous] * nz)
    x0 = np.zeros(cols)
    x0[column[warm]] = 1.0
    warm_mask = np.zeros(m, dtype=bool)
    warm_mask[warm] = True
    sel = np.flatnonzero(warm_mask[problem.entry_view[entries]])
    flags = problem.paired_flags(entries[sel])
    paired_entries = sel[flags]
    x0[len(pool) + z_of[paired_entries[z_of[paired_entries] >= 0]]] = 1.0
    sizes = {"n_vars": int(cols), "n_binary": int(len(pool)), "n_rows": int(rows),
             "nnz": int(matrix.nnz), "pairs": int(len(b))}
    return lp, x0, sizes


_HIGHS_BANNER_SHOWN = False


def _new_highs(highspy):
    """A Highs instance; the first one of the process is made with the C-level stdout shut, so
    that HiGHS's start-up banner does not land on the CLI's output (only the CLI prints)."""
    global _HIGHS_BANNER_SHOWN
    if _HIGHS_BANNER_SHOWN:
        return highspy.Highs()
    _HIGHS_BANNER_SHOWN = True
    with native_output_to(os.devnull, (1,)):
        return highspy.Highs()


def _solve(highspy, lp, x0: np.ndarray | None, time_limit_s: float, seed: int,
           threads: int | None, integer: bool) -> tuple[dict, np.ndarray | None]:
    """Run HiGHS on ``lp``; returns (status, objective, dual bound, gap) and the column values
    (None when no solution)."""
    h = _new_highs(highspy)
    h.setOptionValue("output_flag", False)
    h.setOptionValue("time_limit", float(max(time_limit_s, 1.0)))
    h.setOptionValue("random_seed", int(seed) % 2**31)
    if threads is not None:
        h.setOptionValue("threads", int(threads))
    if integer:
        h.setOptionValue("mip_rel_gap", 1e-6)
    h.passModel(lp)
    if x0 is not None:
        solution = highspy.HighsSolution()
        solution.col_value = list(np.asarray(x0, dtype=np.float64))
        solution.value_valid = True
        h.setSolution(solution)
    h.run()
    status = h.getModelStatus()
    info = h.getInfo()
    names = {highspy.HighsModelStatus.kOptimal: "optimal",
             highspy.HighsModelStatus.kTimeLimit: "time limit"}
    text = names.get(status, h.modelStatusToString(status).lower())
    out: dict = {"status": text}
    solution = h.getSolution()
    values = np.asarray(solution.col_value, dtype=np.float64) if solution.value_valid else None
    if integer:
        out["objective"] = info.objective_function_value if values is not None else None
        out["dual_bound"] = info.mip_dual_bound
        out["gap"] = info.mip_gap
    elif status == highspy.HighsModelStatus.kOptimal:
        out["objective"] = info.objective_function_value
    return out, values


def cover_record(solver: str, problem: CoverProblem, greedy_count: int, final: np.ndarray,
                 improve: ImproveStats | None, ilp: IlpResult | None,
                 angle_deg: tuple[float, float] | None, times: dict[str, float]) -> dict:
    """The "cover" block of plan.json.

    ``count`` is the cover found (before any view-graph repair), ``greedy_count`` the greedy's
    on the same candidates. With the ILP: ``status`` ("optimal" / "time limit"), ``mip_gap``
    and ``dual_bound`` of the model HiGHS solved (``scope``: all candidates, or with the
    triangulation rule a pool of them), and ``lp_bound`` the LP relaxation of the plain
    multi-cover over all candidates, a lower bound on any cover of them (equal to the
    model's own LP relaxation without the rule). Without the ILP status is "heuristic".
    """
    record: dict = {
        "solver": solver,
        "requirement": problem.requirement,
        "requirement_definition": (TRIANGULATION_REQUIREMENT if problem.paired
                                   else VIEWS_REQUIREMENT),
        "triangulation_angle_deg": list(angle_deg) if problem.paired and angle_deg else None,
        "count": int(len(final)),
        "greedy_count": int(greedy_count),
        "status": "heuristic",
        "mip_gap": None,
        "lp_bound": None,
        "dual_bound": None,
        "scope": None,
        "improve": improve.to_json() if improve is not None else None,
        "ilp": ilp.to_json() if ilp is not None else None,
        "times_s": {k: round(v, 4) for k, v in times.items()},
    }
    if ilp is not None:
        record.update(status=ilp.status, mip_gap=_num(ilp.mip_gap),
                      lp_bound=ilp.model.get("plain_lp_bound"),
                      dual_bound=_num(ilp.dual_bound), scope=ilp.model.get("scope"))
    return record

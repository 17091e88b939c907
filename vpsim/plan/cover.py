"""Set multi-cover (Section III-C.2, Eq. 6, Algorithm 3): choose viewpoints so that every
coverable patch is seen by at least gamma of them. This module holds the problem
(:class:`CoverProblem`), its result (:class:`CoverResult`) and what their requirements mean;
the solvers and their parts live beside it:

* :mod:`vpsim.plan.greedy`: the paper's greedy (Algorithm 3, ``greedy_multicover``), its
  generalisation to the pair rule (``greedy_cover``) and the greedy completion of a partial
  selection (``complete_cover``).
* :mod:`vpsim.plan.local_search`: ``improve_cover``, a deterministic, time-bounded local search
  after the greedy: drop redundant views, then replace two views by one wherever one candidate
  can stand in for both.
* :mod:`vpsim.plan.ilp`: ``ilp_multicover``, the multi-cover as an exact integer program solved
  by HiGHS (highspy), warm-started with the greedy (+ improved) cover, with its LP-relaxation
  bound.
* :mod:`vpsim.plan.pairs`: ``PairRule``, the triangulation-angle requirement of structure from
  motion. With it (and gamma >= 2) a view counts for a patch only if it is *paired* there:
  another selected view of the patch sees it along a ray (patch centroid -> camera centre) at
  an angle within [lo, hi] of its own. A patch meets the requirement when at least gamma of
  the selected views that see it are paired (:data:`TRIANGULATION_REQUIREMENT`); for gamma = 2
  that is exactly "the selected views of the patch hold a valid pair". Both solvers honour it.
* :mod:`vpsim.plan.tally`: ``Tally``, the selection's requirement counts. The greedy, the
  completions and the local search keep them in a Tally that rows join and leave
  incrementally (the pairs a row makes with the selected views of its patches), and recompute
  gains only at patches whose requirement is still open: they loop in Python over their moves
  only, never over patches or candidates.
* :mod:`vpsim.plan.cover_record`: the "cover" block of plan.json.

Arrays: the visibility matrix A (M, N) is boolean CSR, M candidate viewpoints by N patches.
"Entries" are A's nonzeros in CSC order (patch by patch, views ascending), shape (nnz,).
A *requirement count* (N,) is what a patch's requirement is judged on: the number of selected
views that see it, or with the pair rule the number of those that are paired.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from vpsim.core.arrays import concat_ranges
from vpsim.plan.pairs import PairRule

VIEWS_REQUIREMENT = "at least gamma selected viewpoints see the patch"
TRIANGULATION_REQUIREMENT = (
    "at least gamma of the selected viewpoints that see the patch are paired: each has another "
    "selected viewpoint of the patch whose ray (patch centroid -> camera centre) makes an angle "
    "within [lo, hi] with its own (gamma = 2: the patch has a valid pair)")
COVERABLE_DEFINITION = ("patches whose requirement all of the plan's candidates together meet "
                        "(seen by >= gamma candidates; with the triangulation rule, >= gamma "
                        "paired candidates)")
PAIR_CHUNK = 4_000_000  # entry pairs handled at once (memory: ~100 bytes each)
PROBES = 64  # rays each ray is first screened against for a partner
SCREEN_MARGIN = 1e-6  # of a cosine: far above a float32 product's rounding of unit rays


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

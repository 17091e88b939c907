"""Set multi-cover (Section III-C.2, Eq. 6, Algorithm 3): choose viewpoints so that every
coverable patch is seen by at least gamma of them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class CoverResult:
    """Outcome of a cover: selected viewpoint rows in selection order, per-patch counts (N,)
    among the selected viewpoints, and which patches were coverable (N,) at all."""

    selected: np.ndarray
    counts: np.ndarray
    coverable: np.ndarray
    gamma: int

    @property
    def coverage(self) -> float:
        """delta: the share of all patches seen by at least gamma selected viewpoints."""
        return float(np.mean(self.counts >= self.gamma)) if len(self.counts) else 0.0


def patch_counts(visibility: sp.csr_matrix, rows: np.ndarray | None = None) -> np.ndarray:
    """How many of the viewpoints ``rows`` (all when None) see each patch: (N,) int."""
    matrix = visibility if rows is None else visibility[np.asarray(rows, dtype=np.int64)]
    return np.asarray(matrix.sum(axis=0)).ravel().astype(np.int64)


def greedy_multicover(visibility: sp.csr_matrix, gamma: int) -> CoverResult:
    """Algorithm 3 on the boolean visibility matrix A (M, N).

    Patches that fewer than ``gamma`` candidates see can never be covered and are dropped first
    (they set delta). Then the viewpoint that sees the most still-uncovered patches is taken,
    until every remaining patch is seen ``gamma`` times (the paper's ``> gamma`` reads as
    ``>= gamma``: a patch needs exactly gamma views). Ties go to the lowest row. Gains are
    updated incrementally, so the whole cover costs O(nnz(A) + n_res M).
    """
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

"""The selection state of a multi-cover: requirement counts kept incrementally as rows join and
leave a selection (:class:`Tally`). Arrays and entries as in :mod:`vpsim.plan.cover`."""

from __future__ import annotations

import numpy as np

from vpsim.core.arrays import concat_ranges
from vpsim.plan.cover import CoverProblem, CoverResult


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

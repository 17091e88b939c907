"""The view graph of a selection, and its repair: structure from motion needs one connected graph.

Incremental SfM registers an image only through matches with images already in the model, so a
plan whose images fall into groups that share no features reconstructs as several models (or
one, with the rest unregistered). Two selected views are *joined* when they share at least k
patches that both see at a usable angle: their rays (patch centroid -> camera centre) differ
by an angle within the triangulation range [lo, hi] (any angle when the plan has no range). A
view that sees fewer than k patches at all (a close-up into a recess of a building: a patch
there is many square metres of texture) is joined by sharing three quarters of what it sees
(and at least half of k) with the other.
:func:`connect_views` adds candidate views until the joined views form one graph.

Arrays: rows index the visibility matrix A (M, N) of a :class:`vpsim.plan.cover.CoverProblem`; a
selection is K rows; shared counts are (K, K) or (M, K) int64.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from vpsim.core.arrays import concat_ranges
from vpsim.plan.cover import CoverProblem

log = logging.getLogger(__name__)

DEFINITION = ("views i, j are joined when they share >= k patches that both see along rays "
              "(patch centroid -> camera centre) at an angle within the triangulation range; "
              "a view seeing n < k patches (n >= k / 2) when they share >= max(k / 2, 3 n / 4)")
SMALL_VIEW_SHARE = 0.75  # of its patches a view seeing fewer than k must share to be joined
MAX_FRONTIER = 300  # candidates tried as the first of two views bridging components


@dataclass
class ViewGraph:
    """Shared patches (K, K) of a selection ``rows`` (K,), how many each pair must share to be
    joined (K, K: see ``need``), its edges (i < j, joined, as positions in ``rows``) and
    component labels (K,)."""

    rows: np.ndarray
    shared: np.ndarray
    k: int
    need: np.ndarray
    labels: np.ndarray
    added: list[int] = field(default_factory=list)
    connected: bool = True
    note: str | None = None

    @property
    def n_components(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0

    def edges(self) -> list[list[int]]:
        """[[i, j, shared], ...] for i < j (positions in ``rows``), joined pairs only."""
        i, j = np.nonzero(np.triu(self.shared >= self.need, 1))
        return [[int(a), int(b), int(self.shared[a, b])] for a, b in zip(i, j, strict=True)]

    def to_json(self, angle_deg: tuple[float, float] | None, repaired: bool,
                time_s: float) -> dict:
        """The "view_graph" block of plan.json (view ids are positions in the plan's
        viewpoints)."""
        sizes = np.bincount(self.labels).tolist() if len(self.labels) else []
        rows = [int(r) for r in self.rows]
        return {"k": self.k, "angle_deg": list(angle_deg) if angle_deg else None,
                "definition": DEFINITION, "repaired": repaired,
                "edges": self.edges(), "n_components": self.n_components,
                "component_sizes": sorted(sizes, reverse=True), "connected": self.connected,
                "components": self.labels.tolist(),
                "added_views": [rows.index(r) for r in self.added],
                "note": self.note, "time_s": round(time_s, 4)}


def shared_patches(problem: CoverProblem, rows: np.ndarray) -> np.ndarray:
    """(K, K) how many patches each two of ``rows`` (K,) both see at a usable angle (the
    problem's pair rule; any angle without one); the diagonal is 0."""
    rows = np.asarray(rows, dtype=np.int64)
    k = len(rows)
    out = np.zeros(k * k, dtype=np.int64)
    if k < 2:
        return out.reshape(k, k)
    mask = np.zeros(problem.shape[0], dtype=bool)
    mask[rows] = True
    entries = problem.selected_entries(mask)
    where = np.full(problem.shape[0], -1, dtype=np.int64)
    where[rows] = np.arange(k)
    pos = where[problem.entry_view[entries]]
    for a, b in problem.pairs_with(entries, entries):
        out += np.bincount(pos[a] * k + pos[b], minlength=k * k)
    return out.reshape(k, k)


def candidate_shared(problem: CoverProblem, rows: np.ndarray,
                     among: np.ndarray | None = None) -> np.ndarray:
    """(C, K) how many patches each candidate of ``among`` (C,) (None: all M) shares with
    each of ``rows`` (K,) at a usable angle (a row with itself: 0)."""
    rows = np.asarray(rows, dtype=np.int64)
    m, k = problem.shape[0], len(rows)
    among = np.arange(m) if among is None else np.asarray(among, dtype=np.int64)
    c = len(among)
    out = np.zeros(c * k, dtype=np.int64)
    if k == 0 or c == 0:
        return out.reshape(c, k)
    mask = np.zeros(m, dtype=bool)
    mask[rows] = True
    sel = problem.selected_entries(mask)
    seen = np.zeros(problem.shape[1], dtype=bool)
    seen[problem.entry_patch[sel]] = True
    indptr = problem.csr.indptr
    span = concat_ranges(indptr[among], indptr[among + 1])
    entries = problem.row_entries[span]
    owner = np.repeat(np.arange(c), np.diff(indptr)[among])
    keep = seen[problem.entry_patch[entries]]
    entries, owner = entries[keep], owner[keep]
    where = np.full(m, -1, dtype=np.int64)
    where[rows] = np.arange(k)
    pos = where[problem.entry_view[sel]]
    for a, b in problem.pairs_with(entries, sel):
        out += np.bincount(owner[a] * k + pos[b], minlength=c * k)
    return out.reshape(c, k)


def need(problem: CoverProblem, rows: np.ndarray, others: np.ndarray, k: int) -> np.ndarray:
    """(R, O) how many patches each of ``rows`` (R,) must share with each of ``others`` (O,)
    to be joined: k; when the one of the two seeing fewer patches sees fewer than k, but at
    least half of k, SMALL_VIEW_SHARE of what it sees (at least half of k): a view of one or
    two patches bridges nothing."""
    seen = np.diff(problem.csr.indptr)
    rows, others = np.asarray(rows, dtype=np.int64), np.asarray(others, dtype=np.int64)
    fewer = np.minimum.outer(seen[rows], seen[others])
    half = (k + 1) // 2
    small = np.maximum(half, np.ceil(SMALL_VIEW_SHARE * fewer).astype(np.int64))
    return np.where((fewer >= half) & (fewer < k), np.minimum(k, small), k)


def view_graph(problem: CoverProblem, rows: np.ndarray, k: int) -> ViewGraph:
    """The view graph of the selection ``rows`` (K,) with threshold ``k`` shared patches."""
    rows = np.asarray(rows, dtype=np.int64)
    shared = shared_patches(problem, rows)
    required = need(problem, rows, rows, k)
    if len(rows) == 0:
        return ViewGraph(rows, shared, k, required, np.zeros(0, dtype=np.int64))
    _, labels = connected_components(sp.csr_matrix(shared >= required), directed=False)
    return ViewGraph(rows, shared, k, required, _ordered_labels(labels))


def _ordered_labels(labels: np.ndarray) -> np.ndarray:
    """Component labels renumbered by decreasing size (ties: first member), (K,)."""
    sizes = np.bincount(labels)
    first = np.array([np.flatnonzero(labels == c)[0] for c in range(len(sizes))])
    order = np.lexsort((first, -sizes))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank[labels].astype(np.int64)


def connect_views(problem: CoverProblem, rows: np.ndarray, k: int,
                  max_added: int | None = None) -> ViewGraph:
    """Add candidates to the selection ``rows`` (K,) until its view graph is connected.

    Each step adds the candidate joined (>= k shared patches) to the most components, ties
    to the largest ones in total, then the lowest row. When no single candidate joins two
    components, two are added: for the components from the smallest up, the candidate
    joined to it and the one joined to another component that together share the most
    patches (a path of two new views). When neither works, or after ``max_added`` views
    (None: as many as the selection had), the graph is left disconnected and its ``note``
    says why. Returns the final graph; ``added`` lists the rows added in order. Each row's
    shared patches with every candidate are counted once, when the row first needs them.
    """
    rows = [int(r) for r in rows]
    limit = len(rows) if max_added is None else max_added
    added: list[int] = []
    columns: dict[int, np.ndarray] = {}
    while True:
        graph = view_graph(problem, np.array(rows, dtype=np.int64), k)
        graph.added = list(added)
        if graph.n_components <= 1:
            return graph
        if len(added) >= limit:
            graph.connected = False
            graph.note = (f"still {graph.n_components} components after adding {len(added)} "
                          f"views (the limit)")
            return graph
        step = _bridge(problem, graph, k, columns)
        if not step:
            graph.connected = False
            graph.note = (f"{graph.n_components} components: no candidate (or two) joins "
                          f"any of them to another (>= {k} shared patches, or 3/4 of what a "
                          f"view seeing fewer sees); {_stranded(problem, graph)}")
            return graph
        rows.extend(step)
        added.extend(step)
        log.debug("view graph: %d components; added rows %s", graph.n_components, step)


def _stranded(problem: CoverProblem, graph: ViewGraph, shown: int = 5) -> str:
    """Which views are outside the largest component and how close each comes to joining
    it: the patches it sees and the most it shares with a view of another component (the
    first ``shown``; views are positions in the selection)."""
    outside = np.flatnonzero(graph.labels != 0)
    seen = np.diff(problem.csr.indptr)[graph.rows]
    parts = []
    for p in outside[:shown]:
        other = np.flatnonzero(graph.labels != graph.labels[p])
        q = other[int(np.argmax(graph.shared[p, other]))]
        parts.append(f"view {int(p)} sees {int(seen[p])} patches and shares at "
                     f"most {int(graph.shared[p, q])} with view {int(q)} of another "
                     f"component (needs {int(graph.need[p, q])})")
    more = f"; and {len(outside) - shown} more views" if len(outside) > shown else ""
    return "; ".join(parts) + more


def _bridge(problem: CoverProblem, graph: ViewGraph, k: int,
            columns: dict[int, np.ndarray]) -> list[int]:
    """One repair step of :func:`connect_views`: the rows to add (1 or 2), or [].

    ``columns``: each row's :func:`candidate_shared` column (M,) so far (added to). A single
    bridge is joined to a component other than the largest, so the largest component's
    rows are counted only against the candidates joined to another one, and against all
    candidates only when no single bridge exists."""
    m = problem.shape[0]
    n_comp = graph.n_components
    big = graph.labels == 0  # the largest component (labels go by decreasing size)
    joined = np.zeros((m, n_comp), dtype=bool)  # candidate joined to component
    _join(problem, graph, k, columns, ~big, joined)
    near = np.flatnonzero(joined[:, 1:].any(axis=1))
    rows = graph.rows[big]
    joined[near, 0] = (candidate_shared(problem, rows, near)
                       >= need(problem, near, rows, k)).any(axis=1)
    joined[graph.rows] = False
    sizes = np.bincount(graph.labels, minlength=n_comp)
    count = joined.sum(axis=1)
    if count.max(initial=0) >= 2:
        size = joined @ sizes
        best = np.lexsort((np.arange(m), -size, -count))[0]
        return [int(best)]
    links = _join(problem, graph, k, columns, np.ones(len(graph.rows), dtype=bool), joined)
    for comp in np.argsort(sizes, kind="stable"):  # smallest first
        first = np.flatnonzero(joined[:, comp])
        if len(first) == 0:
            continue
        others = np.flatnonzero(joined.any(axis=1) & ~joined[:, comp])
        if len(others) == 0:
            continue
        strength = links[first][:, graph.labels == comp].sum(axis=1)
        first = first[np.lexsort((first, -strength))][:MAX_FRONTIER]
        between = candidate_shared(problem, first, others)  # (others, first)
        between = np.where(between >= need(problem, others, first, k), between, -1)
        if between.max(initial=-1) < 0:
            continue
        o, f = np.unravel_index(np.argmax(between), between.shape)  # first max: lowest rows
        return [int(first[f]), int(others[o])]
    return []


def _join(problem: CoverProblem, graph: ViewGraph, k: int, columns: dict[int, np.ndarray],
          which: np.ndarray, joined: np.ndarray) -> np.ndarray:
    """Fill ``joined`` (M, C) for the components of the graph rows chosen by ``which`` (K,)
    bool from their full columns (counted once, into ``columns``); returns the links (M, K)
    (>= k shared patches; False for the rows not chosen and for the graph's own rows)."""
    m = problem.shape[0]
    chosen = [int(r) for r in graph.rows[which]]
    missing = [r for r in chosen if r not in columns]
    if missing:
        columns.update(zip(missing, candidate_shared(problem, np.array(missing)).T,
                           strict=True))
    links = np.zeros((m, len(graph.rows)), dtype=bool)
    for i in np.flatnonzero(which):
        row = graph.rows[i : i + 1]
        links[:, i] = columns[int(row[0])] >= need(problem, np.arange(m), row, k)[:, 0]
    links[graph.rows] = False
    for c in np.unique(graph.labels[which]):
        joined[:, c] = links[:, graph.labels == c].any(axis=1)
    return links

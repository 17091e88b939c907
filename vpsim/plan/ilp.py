"""The exact multi-cover (:func:`ilp_multicover`): an integer program solved by HiGHS
(highspy), with or without the triangulation pair rule, warm-started with a feasible cover.
Arrays and entries as in :mod:`vpsim.plan.cover`."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from vpsim.core.native import native_output_to
from vpsim.plan.cover import CoverProblem

log = logging.getLogger(__name__)

ILP_PAIR_BUDGET = 500_000  # pair rule: sum_p n_p^2 of the ILP's pool (statue: ~60 views,
#                            solved in ~10 s; 90 views did not close in 60 s)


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

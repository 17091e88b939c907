import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from vpsim.plan.cover import CoverProblem, patch_counts
from vpsim.plan.greedy import greedy_cover, greedy_multicover
from vpsim.plan.ilp import ilp_multicover
from vpsim.plan.local_search import improve_cover
from vpsim.plan.pairs import PairRule
from vpsim.plan.tally import Tally


def test_greedy_multicover_on_a_hand_made_instance_with_gamma_2():
    # rows: viewpoints, columns: patches. Patch 5 is seen by one viewpoint only: uncoverable.
    a = np.array([
        [1, 1, 1, 1, 0, 0],  # v0 sees 4
        [1, 1, 0, 0, 0, 1],  # v1
        [0, 0, 1, 1, 1, 0],  # v2
        [1, 0, 1, 0, 1, 0],  # v3
        [0, 1, 0, 1, 1, 0],  # v4
    ], dtype=bool)
    result = greedy_multicover(sp.csr_matrix(a), gamma=2)
    # v0 first (4 open patches); then v2, v3, v4 tie at 3 -> v2 (lowest row). Now patches 2, 3
    # are done and 0, 1, 4 need one more view each: v1 (0, 1), v3 (0, 4), v4 (1, 4) tie at 2
    # -> v1; then patch 4 needs one: v3 and v4 tie -> v3.
    assert result.selected.tolist() == [0, 2, 1, 3]
    assert result.coverable.tolist() == [True, True, True, True, True, False]
    assert np.all(result.counts[:5] >= 2)
    assert result.coverage == 5 / 6
    np.testing.assert_array_equal(result.counts, patch_counts(sp.csr_matrix(a), result.selected))


def test_gamma_1_is_plain_set_cover():
    a = sp.csr_matrix(np.array([[1, 1, 0], [0, 1, 1], [1, 1, 1]], dtype=bool))
    result = greedy_multicover(a, gamma=1)
    assert result.selected.tolist() == [2]
    assert result.coverage == 1.0


def test_empty_visibility_gives_zero_coverage_and_no_viewpoints():
    result = greedy_multicover(sp.csr_matrix((4, 7), dtype=bool), gamma=2)
    assert len(result.selected) == 0
    assert result.coverage == 0.0


def test_cover_is_valid_on_random_instances():
    rng = np.random.default_rng(0)
    for gamma in (1, 2, 3):
        a = sp.csr_matrix(rng.random((300, 400)) < 0.03)
        result = greedy_multicover(a, gamma)
        counts = patch_counts(a)
        assert np.array_equal(result.coverable, counts >= gamma)
        assert np.all(result.counts[result.coverable] >= gamma)
        assert len(set(result.selected.tolist())) == len(result.selected)


# -- beyond the paper: exact cover, improvement, triangulation rule ---------------------------

def random_instance(rng, m, n, density=0.5):
    """Visibility (m, n), camera positions (m, 3) around patch centroids (n, 3) near 0."""
    a = sp.csr_matrix(rng.random((m, n)) < density)
    positions = rng.normal(size=(m, 3)) * 3.0
    centroids = rng.normal(size=(n, 3)) * 0.3
    return a, positions, centroids


def angle_deg(positions, centroid, i, j):
    u = positions[i] - centroid
    v = positions[j] - centroid
    cos = u @ v / np.linalg.norm(u) / np.linalg.norm(v)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def paired_counts(a, positions, centroids, rows, lo, hi):
    """Brute force: per patch, the selected views with a partner at an angle in [lo, hi]."""
    dense = a.toarray()
    out = np.zeros(a.shape[1], dtype=int)
    for p in range(a.shape[1]):
        seeing = [r for r in rows if dense[r, p]]
        out[p] = sum(any(lo <= angle_deg(positions, centroids[p], i, j) <= hi
                         for j in seeing if j != i) for i in seeing)
    return out


def brute_optimum(problem):
    m = problem.shape[0]
    for k in range(m + 1):
        for combo in itertools.combinations(range(m), k):
            if problem.feasible(np.array(combo, dtype=np.int64)):
                return k
    raise AssertionError("the full set is always feasible")


def small_problems(seed, count, paired):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        m, n = int(rng.integers(6, 12)), int(rng.integers(5, 14))
        gamma = int(rng.integers(2, 4)) if paired else int(rng.integers(1, 4))
        a, positions, centroids = random_instance(rng, m, n)
        rule = PairRule.from_geometry(a, positions, centroids, (5.0, 60.0)) if paired else None
        yield CoverProblem(a, gamma, rule), (a, positions, centroids)


def test_pair_rule_counts_match_the_definition_by_brute_force():
    for problem, (a, positions, centroids) in small_problems(3, 15, paired=True):
        rng = np.random.default_rng(len(positions))
        assert np.array_equal(problem.capacity, paired_counts(a, positions, centroids,
                                                              range(a.shape[0]), 5, 60))
        for _ in range(4):
            rows = np.flatnonzero(rng.random(a.shape[0]) < 0.5)
            assert np.array_equal(problem.counts(rows),
                                  paired_counts(a, positions, centroids, rows, 5, 60))


def test_pair_rule_on_a_hand_made_patch():
    # one patch at the origin; views at 0, 3, 20 and 70 degrees around it, 2 m away
    angles = np.radians([0.0, 3.0, 20.0, 70.0])
    positions = 2.0 * np.stack([np.sin(angles), np.zeros(4), np.cos(angles)], axis=1)
    a = sp.csr_matrix(np.ones((4, 1), dtype=bool))
    rule = PairRule.from_geometry(a, positions, np.zeros((1, 3)), (5.0, 40.0))
    problem = CoverProblem(a, 2, rule)
    assert problem.counts(np.array([0, 1])).tolist() == [0]  # 3 deg: too narrow
    assert problem.counts(np.array([0, 3])).tolist() == [0]  # 70 deg: too wide
    assert problem.counts(np.array([0, 2])).tolist() == [2]  # 20 deg: a valid pair
    assert problem.counts(np.array([0, 1, 2, 3])).tolist() == [3]  # 70 deg view unpaired
    assert problem.coverable.tolist() == [True]
    result = greedy_cover(problem)
    assert len(result.selected) == 2 and result.coverage == 1.0
    assert 5 <= angle_deg(positions, np.zeros(3), *result.selected) <= 40
    # a patch whose views never make a valid pair is not coverable under the rule
    far = CoverProblem(a[[0, 1, 3]], 2, PairRule.from_geometry(a[[0, 1, 3]], positions[[0, 1, 3]],
                                                               np.zeros((1, 3)), (5.0, 40.0)))
    assert far.coverable.tolist() == [False] and len(greedy_cover(far).selected) == 0


@pytest.mark.parametrize("paired", [False, True])
def test_ilp_finds_the_brute_force_optimum_and_the_lp_bound_is_below_it(paired):
    for problem, _ in small_problems(11 + paired, 12, paired):
        greedy = greedy_cover(problem)
        optimum = brute_optimum(problem)
        result = ilp_multicover(problem, greedy.selected, time_limit_s=20)
        assert result.status == "optimal"
        assert result.count == len(result.selected) == optimum
        assert problem.feasible(result.selected)
        assert result.lp_bound <= optimum + 1e-6
        assert result.mip_gap == pytest.approx(0.0, abs=1e-6)
        assert len(greedy.selected) >= optimum


@pytest.mark.parametrize("paired", [False, True])
def test_improvement_keeps_coverage_and_never_adds_views(paired):
    for problem, _ in small_problems(21 + paired, 12, paired):
        greedy = greedy_cover(problem)
        rows, stats = improve_cover(problem, greedy.selected, rounds=40, seed=1)
        assert problem.feasible(rows)
        assert np.all(problem.counts(rows)[problem.coverable] >= problem.gamma)
        assert len(rows) <= len(greedy.selected) and stats.after == len(rows)
        assert stats.before == len(greedy.selected) and len(set(rows.tolist())) == len(rows)
        again, _ = improve_cover(problem, greedy.selected, rounds=40, seed=1)
        assert np.array_equal(rows, again)  # deterministic


def test_improvement_on_a_larger_instance_beats_or_matches_greedy():
    rng = np.random.default_rng(5)
    a = sp.csr_matrix(rng.random((300, 400)) < 0.03)
    problem = CoverProblem(a, 2)
    greedy = greedy_multicover(a, 2)
    rows, stats = improve_cover(problem, greedy.selected, rounds=100)
    assert problem.feasible(rows) and len(rows) <= len(greedy.selected)
    assert stats.removed_redundant + stats.two_for_one + stats.rounds_improving >= 0


def test_removal_drops_a_redundant_view():
    # v2 sees exactly what v0 and v1 together see twice over: any cover with all three can
    # lose one
    a = sp.csr_matrix(np.array([[1, 1, 1], [1, 1, 1], [1, 1, 1]], dtype=bool))
    problem = CoverProblem(a, 2)
    rows, stats = improve_cover(problem, np.array([0, 1, 2]), rounds=0)
    assert len(rows) == 2 and stats.removed_redundant == 1 and problem.feasible(rows)


@pytest.mark.parametrize("solver", ["greedy", "improve", "ilp"])
def test_every_covered_patch_has_a_valid_pair_among_the_selected_views(solver):
    rng = np.random.default_rng(8)
    a, positions, centroids = random_instance(rng, 40, 60, density=0.4)
    lo, hi = 10.0, 35.0
    problem = CoverProblem(a, 2, PairRule.from_geometry(a, positions, centroids, (lo, hi)))
    rows = greedy_cover(problem).selected
    if solver != "greedy":
        rows, _ = improve_cover(problem, rows, rounds=30)
    if solver == "ilp":
        rows = ilp_multicover(problem, rows, time_limit_s=30).selected
    dense = a.toarray()
    for p in np.flatnonzero(problem.coverable):
        seeing = [r for r in rows if dense[r, p]]
        assert any(lo <= angle_deg(positions, centroids[p], i, j) <= hi
                   for i, j in itertools.combinations(seeing, 2)), (solver, p)
    result = problem.result(rows)
    assert result.requirement == "triangulation" and result.coverage == problem.coverable.mean()
    np.testing.assert_array_equal(result.view_counts, patch_counts(a, rows))


def test_greedy_multicover_takes_the_rule_and_ignores_it_for_gamma_1():
    rng = np.random.default_rng(2)
    a, positions, centroids = random_instance(rng, 20, 30)
    rule = PairRule.from_geometry(a, positions, centroids, (5.0, 40.0))
    plain = greedy_multicover(a, 1)
    assert np.array_equal(greedy_multicover(a, 1, rule).selected, plain.selected)
    paired = greedy_multicover(a, 2, rule)
    assert paired.requirement == "triangulation"
    assert np.all(paired.counts[paired.coverable] >= 2)


def test_ilp_with_the_rule_on_a_pool_keeps_the_rule_and_reports_both_bounds():
    rng = np.random.default_rng(4)
    a, positions, centroids = random_instance(rng, 60, 50, density=0.3)
    problem = CoverProblem(a, 2, PairRule.from_geometry(a, positions, centroids, (5.0, 50.0)))
    warm, _ = improve_cover(problem, greedy_cover(problem).selected, rounds=20)
    result = ilp_multicover(problem, warm, time_limit_s=20, pool_size=25)
    assert problem.feasible(result.selected) and result.count <= len(warm)
    assert result.model["pool"] == max(25, len(warm))
    assert result.model["plain_lp_bound"] <= result.count + 1e-6


@pytest.mark.parametrize("paired", [False, True])
def test_tally_counts_match_a_recount_through_moves_and_rollbacks(paired):
    for problem, _ in small_problems(31 + paired, 10, paired):
        rng = np.random.default_rng(problem.shape[0])
        tally = Tally(problem)
        for step in range(30):
            if step % 10 == 0:
                tally.checkpoint() if tally._log is None else tally.rollback()
            row = int(rng.integers(problem.shape[0]))
            if tally.mask[row]:
                tally.remove(row)
            else:
                tally.add(row)
            rows = np.flatnonzero(tally.mask)
            full = problem.counts(rows)
            assert np.array_equal(tally.count[problem.coverable], full[problem.coverable])
            assert np.array_equal(tally.result(rows).counts, full)
        if tally._log is not None:
            tally.rollback()


def test_a_large_random_instance_keeps_its_greedy_and_improved_covers_feasible():
    rng = np.random.default_rng(12)
    a, positions, centroids = random_instance(rng, 400, 600, density=0.08)
    problem = CoverProblem(a, 2, PairRule.from_geometry(a, positions, centroids, (5.0, 40.0)))
    greedy = greedy_cover(problem)
    assert np.array_equal(greedy.counts, problem.counts(greedy.selected))
    rows, stats = improve_cover(problem, greedy.selected, rounds=50, seed=3)
    assert problem.feasible(rows) and len(rows) <= len(greedy.selected)
    assert stats.stopped == "converged"


def test_a_ray_is_never_its_own_partner_even_from_zero_degrees():
    # two views 50 degrees apart at one patch, range 0-40 deg: no pair, so not coverable
    angles = np.radians([0.0, 50.0])
    positions = 2.0 * np.stack([np.sin(angles), np.zeros(2), np.cos(angles)], axis=1)
    a = sp.csr_matrix(np.ones((2, 1), dtype=bool))
    problem = CoverProblem(a, 2, PairRule.from_geometry(a, positions, np.zeros((1, 3)),
                                                        (0.0, 40.0)))
    assert problem.has_partner.tolist() == [False, False]
    assert problem.coverable.tolist() == [False] and len(greedy_cover(problem).selected) == 0

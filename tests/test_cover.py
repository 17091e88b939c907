import numpy as np
import scipy.sparse as sp

from vpsim.cover import greedy_multicover, patch_counts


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

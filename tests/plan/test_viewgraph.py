"""The view graph of a selection and its repair into one connected graph (vpsim.plan.viewgraph)."""

import numpy as np
import scipy.sparse as sp

from vpsim.plan.cover import CoverProblem
from vpsim.plan.pairs import PairRule
from vpsim.plan.viewgraph import candidate_shared, connect_views, shared_patches, view_graph


def matrix(rows: dict[int, range | list[int]], m: int, n: int) -> sp.csr_matrix:
    """Visibility (m, n) from {view: patches seen}."""
    a = np.zeros((m, n), dtype=bool)
    for view, patches in rows.items():
        a[view, list(patches)] = True
    return sp.csr_matrix(a)


def two_islands(extra: dict[int, range | list[int]], m: int) -> CoverProblem:
    """Views 0, 1 see patches 0-9, views 2, 3 see patches 10-19: two components; ``extra``
    adds candidates."""
    seen = {0: range(0, 10), 1: range(0, 10), 2: range(10, 20), 3: range(10, 20), **extra}
    return CoverProblem(matrix(seen, m, 30), 2)


def test_shared_patches_and_components_of_a_disconnected_selection():
    problem = two_islands({}, 4)
    shared = shared_patches(problem, np.arange(4))
    assert shared.tolist() == [[0, 10, 0, 0], [10, 0, 0, 0], [0, 0, 0, 10], [0, 0, 10, 0]]
    graph = view_graph(problem, np.arange(4), k=3)
    assert graph.n_components == 2 and graph.labels.tolist() == [0, 0, 1, 1]
    assert graph.edges() == [[0, 1, 10], [2, 3, 10]]


def test_repair_adds_the_candidate_that_joins_both_components():
    # candidate 4 sees 5-14 (5 patches with each island), candidate 5 only island A
    problem = two_islands({4: range(5, 15), 5: range(0, 10)}, 6)
    np.testing.assert_array_equal(candidate_shared(problem, np.arange(4))[4], [5, 5, 5, 5])
    graph = connect_views(problem, np.arange(4), k=3)
    assert graph.connected and graph.n_components == 1
    assert graph.added == [4] and graph.rows.tolist() == [0, 1, 2, 3, 4]
    record = graph.to_json(None, True, 0.0)
    assert record["n_components"] == 1 and record["added_views"] == [4]
    assert [0, 4, 5] in record["edges"] and [2, 4, 5] in record["edges"]


def test_repair_bridges_with_two_views_when_no_single_one_does():
    # 4 shares 5-9 with island A and 20-24 with 5; 5 shares 10-14 with island B
    problem = two_islands({4: [*range(5, 10), *range(20, 25)],
                           5: [*range(20, 25), *range(10, 15)]}, 6)
    graph = connect_views(problem, np.arange(4), k=3)
    assert graph.connected and sorted(graph.added) == [4, 5]


def test_repair_reports_when_the_graph_cannot_be_connected():
    problem = two_islands({4: range(0, 2), 5: range(18, 20)}, 6)  # too little shared
    graph = connect_views(problem, np.arange(4), k=3)
    assert not graph.connected and graph.added == [] and graph.n_components == 2
    assert "no candidate" in graph.note
    # ... and which views are stranded, how close each came: views 2 and 3 see 10 patches,
    # share none with island A (views 0, 1), and need 3
    assert "view 2 sees 10 patches and shares at most 0 with view 0 of another component " \
        "(needs 3); view 3 sees 10 patches" in graph.note
    record = graph.to_json(None, True, 0.0)
    assert record["connected"] is False and record["component_sizes"] == [2, 2]


def test_shared_patches_count_only_usable_angles():
    # two views of one patch 2 m away, 2 degrees apart (too narrow) or 20 degrees apart
    def problem_for(angle_deg: float) -> CoverProblem:
        angles = np.radians([0.0, angle_deg])
        positions = 2.0 * np.stack([np.sin(angles), np.zeros(2), np.cos(angles)], axis=1)
        a = sp.csr_matrix(np.ones((2, 1), dtype=bool))
        return CoverProblem(a, 2, PairRule.from_geometry(a, positions, np.zeros((1, 3)),
                                                         (5.0, 40.0)))
    assert shared_patches(problem_for(2.0), np.arange(2))[0, 1] == 0
    assert shared_patches(problem_for(20.0), np.arange(2))[0, 1] == 1


def test_the_report_draws_the_view_graph():
    import base64
    from types import SimpleNamespace

    import trimesh

    from vpsim.eval.report import view_graph_caption, view_graph_figure

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    angles = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    viewpoints = [{"position": [2 * np.cos(t), 2 * np.sin(t), 1.0]} for t in angles]
    graph = {"k": 10, "angle_deg": [5.0, 40.0], "edges": [[0, 1, 40], [1, 2, 12], [3, 4, 30]],
             "n_components": 2, "component_sizes": [3, 2], "components": [0, 0, 0, 1, 1],
             "added_views": [2]}
    data = SimpleNamespace(view_graph=graph, viewpoints=viewpoints,
                           patch_corners=np.asarray(box.triangles))
    png = base64.b64decode(view_graph_figure(data))
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    caption = view_graph_caption(graph, 5)
    assert "k = 10" in caption and "2 components" in caption and "1 added" in caption
    data.view_graph = None
    assert view_graph_figure(data) is None


def test_the_bridge_is_the_best_over_all_candidates_with_three_components():
    # islands A (views 0-2, patches 0-9), B (3-4, 10-19), C (5, 20-29); candidates 6-11 join
    # them in different ways: the repair must pick what a full count over every candidate
    # and component picks (most components, then the largest in total, then the lowest row)
    seen = {0: range(0, 10), 1: range(0, 10), 2: range(0, 10), 3: range(10, 20),
            4: range(10, 20), 5: range(20, 30), 6: range(15, 25), 7: range(5, 15),
            8: [*range(5, 10), *range(25, 30)], 9: range(0, 12), 10: range(8, 12),
            11: [*range(0, 5), *range(14, 18), *range(26, 30)]}
    problem = CoverProblem(matrix(seen, 12, 30), 2)
    rows, k = np.arange(6), 4
    graph = view_graph(problem, rows, k)
    assert graph.n_components == 3
    links = candidate_shared(problem, rows) >= k
    links[rows] = False
    joined = np.stack([links[:, graph.labels == c].any(axis=1) for c in range(3)], axis=1)
    count, size = joined.sum(axis=1), joined @ np.bincount(graph.labels)
    expected = int(np.lexsort((np.arange(12), -size, -count))[0])
    repaired = connect_views(problem, rows, k)
    assert repaired.added == [expected] == [11] and repaired.connected


def test_a_view_seeing_fewer_than_k_patches_joins_by_sharing_most_of_what_it_sees():
    # k = 8: view 4 sees 10-16 (7 patches) and shares 6 (>= 3/4 of 7) with view 2 (10-19);
    # view 5 sees 0-2 and 10-14 (8 = k patches): it needs all 8 shared, and shares 5 with
    # view 2; view 6 sees 3 patches (under k / 2): it joins nothing, though view 2 sees them
    problem = two_islands({2: range(11, 20), 4: range(10, 17), 5: [0, 1, 2, *range(10, 15)],
                           6: range(12, 15)}, 7)
    graph = view_graph(problem, np.array([0, 2, 4, 5, 6]), k=8)
    assert graph.need[1, 2] == 6 and graph.need[1, 3] == 8 and graph.need[1, 4] == 8
    assert graph.edges() == [[1, 2, 6]]
    assert graph.labels.tolist() == [1, 0, 0, 2, 3]

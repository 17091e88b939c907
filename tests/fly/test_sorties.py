"""Battery sorties (vpsim.fly.sorties): every sortie fits the battery, and the total is the
least, checked against brute force."""

import itertools

import numpy as np
import pytest

from vpsim.fly.sorties import best_sorties, sortie_time, split_tour


def hand_made(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flying times (n + 1, n + 1) s at 5 m/s between a take-off point at the origin and n
    viewpoints scattered over 200 m, and 2 s at each viewpoint."""
    rng = np.random.default_rng(seed)
    points = np.vstack([[0.0, 0.0, 0.0], rng.uniform([-100, -100, 5], [100, 100, 60], (n, 3))])
    travel = np.linalg.norm(points[:, None] - points[None], axis=2) / 5.0
    return travel, np.full(n, 2.0)


def a_budget(travel, service, share: float) -> float:
    """A battery of ``share`` of the identity tour's time, but enough for any one viewpoint."""
    n = len(service)
    alone = max(sortie_time([k], travel, service) for k in range(1, n + 1))
    return max(share * sortie_time(np.arange(1, n + 1), travel, service), 1.05 * alone)


def every_split(order: np.ndarray, travel, service, budget: float) -> float:
    """The least total over every way of cutting ``order`` into consecutive sorties."""
    best = np.inf
    for cuts in itertools.product([False, True], repeat=len(order) - 1):
        parts = np.split(order, [k + 1 for k, cut in enumerate(cuts) if cut])
        times = [sortie_time(p, travel, service) for p in parts]
        if max(times) <= budget:
            best = min(best, sum(times))
    return best


@pytest.mark.parametrize("seed", range(4))
def test_split_is_the_best_cut_of_the_tour_and_every_sortie_fits(seed: int) -> None:
    travel, service = hand_made(8, seed)
    order = np.random.default_rng(seed).permutation(8) + 1
    budget = a_budget(travel, service, 0.45)
    sorties = split_tour(order, travel, service, budget)
    assert (len(sorties.stops) >= 2) == (sortie_time(order, travel, service) > budget)
    assert np.concatenate(sorties.stops).tolist() == order.tolist()  # the order is kept
    assert all(t <= budget for t in sorties.times_s)
    assert sorties.times_s == pytest.approx([sortie_time(s, travel, service)
                                             for s in sorties.stops])
    assert sorties.total_s == pytest.approx(every_split(order, travel, service, budget))


def test_a_battery_for_the_whole_tour_is_one_sortie() -> None:
    travel, service = hand_made(8, 5)
    order = np.arange(1, 9)
    sorties = split_tour(order, travel, service, 1e9)
    assert len(sorties.stops) == 1 and sorties.total_s == sortie_time(order, travel, service)
    assert split_tour(np.zeros(0, dtype=int), travel, service, 1.0).stops == []


def test_a_viewpoint_out_of_range_of_one_battery_is_named() -> None:
    travel, service = hand_made(4, 6)
    far = int(np.argmax(travel[0, 1:])) + 1
    budget = 2 * travel[0, far]  # the farthest cannot be reached and returned from
    with pytest.raises(ValueError, match=f"viewpoint {far} needs"):
        split_tour(np.arange(1, 5), travel, service, budget)
    with pytest.raises(ValueError, match="one battery"):
        best_sorties(travel, service, budget)


@pytest.mark.parametrize("seed", range(3))
def test_best_sorties_are_the_optimum_over_every_order_and_partition(seed: int) -> None:
    n = 6
    travel, service = hand_made(n, 10 + seed)
    budget = a_budget(travel, service, 0.5)
    brute = min(every_split(np.array(perm), travel, service, budget)
                for perm in itertools.permutations(range(1, n + 1)))
    sorties = best_sorties(travel, service, budget)
    assert sorted(np.concatenate(sorties.stops).tolist()) == list(range(1, n + 1))
    assert all(t <= budget for t in sorties.times_s)
    assert sorties.total_s == pytest.approx(brute)
    # the split of a good tour is never better than the optimum
    order = np.concatenate(sorties.stops)
    assert split_tour(order, travel, service, budget).total_s >= sorties.total_s - 1e-9

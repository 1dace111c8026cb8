"""The keep-fp32 search (quantize/sensitivity.py) on models of a graph's error (its int8 nodes' errors
added, or independent ones as a root sum square), where the answer is known: it must keep what the
full per-node sweep keeps, with fewer measurements, and stop at the shortest passing prefix."""

import math
import random

import pytest

from rtvla_edge.quantize.sensitivity import search_fp32_keep


def errors_of(shares: dict[str, float], combine):
    """share_alone / meets_budget(bound) for a graph whose error combines its int8 nodes' shares."""
    def share_alone(group):
        return combine([shares[n] for n in group])

    def meets_budget_at(bound):
        return lambda kept: combine([s for n, s in shares.items() if n not in kept]) <= bound

    return share_alone, meets_budget_at


def added(values):
    return sum(values)


def root_sum_square(values):
    """Independent rounding errors: how a graph's error grows with its int8 nodes."""
    return math.sqrt(sum(v * v for v in values))


@pytest.mark.parametrize("seed", range(6))
def test_grouped_search_keeps_what_the_full_sweep_keeps_with_fewer_measurements(seed):
    rng = random.Random(seed)
    # 97 nodes like rtvla-small's: most small, a few sensitive ones anywhere in the graph.
    shares = {f"n{i}": rng.uniform(0.0, 0.05) for i in range(97)}
    for name in rng.sample(sorted(shares), 6):
        shares[name] = rng.uniform(0.15, 0.35)
    share_alone, meets_budget_at = errors_of(shares, root_sum_square)
    top4 = sorted(shares, key=shares.get, reverse=True)[:4]
    bound = root_sum_square([s for n, s in shares.items() if n not in top4]) * 1.0001  # exactly 4 to keep
    meets_budget = meets_budget_at(bound)
    grouped = search_fp32_keep(list(shares), share_alone, meets_budget, group_size=8)
    full = search_fp32_keep(list(shares), share_alone, meets_budget, group_size=1)
    assert grouped.kept == full.kept == 4
    assert set(grouped.ranking[:4]) == set(full.ranking[:4]) == set(top4)
    assert full.evaluations["groups_alone"] == 97
    assert grouped.evaluations["groups_alone"] < 97 / 2, grouped.evaluations
    # Every node is accounted for: ranked alone, or in a group left whole with the share it was measured at.
    in_groups = [n for names, _ in grouped.group_shares for n in names]
    assert sorted(grouped.ranking + in_groups) == sorted(shares)
    assert all(share == pytest.approx(share_alone(names)) for names, share in grouped.group_shares)
    assert all(grouped.node_shares[n] == shares[n] for n in grouped.ranking)


@pytest.mark.parametrize("combine", [added, root_sum_square])
def test_the_keep_length_is_the_shortest_prefix_of_the_ranking_that_passes(combine):
    rng = random.Random(7)
    shares = {f"n{i}": rng.uniform(0.0, 0.3) for i in range(40)}
    share_alone, meets_budget_at = errors_of(shares, combine)
    meets_budget = meets_budget_at(combine(list(shares.values())) * 0.3)
    search = search_fp32_keep(list(shares), share_alone, meets_budget, group_size=8)
    assert meets_budget(search.ranking[:search.kept]) and not meets_budget(search.ranking[:search.kept - 1])


def test_the_ranked_nodes_come_out_most_sensitive_first_when_errors_add_up():
    shares = {f"n{i}": 0.01 * (i % 7) for i in range(30)} | {"n5": 0.5, "n17": 0.4, "n29": 0.3}
    share_alone, meets_budget_at = errors_of(shares, added)
    meets_budget = meets_budget_at(sum(shares.values()) - 1.15)
    search = search_fp32_keep(list(shares), share_alone, meets_budget, group_size=8)
    assert search.ranking[:3] == ["n5", "n17", "n29"] and search.kept == 3


def test_keeping_every_node_is_the_answer_when_nothing_less_passes():
    shares = {f"n{i}": 0.1 for i in range(5)}
    share_alone, _ = errors_of(shares, added)
    search = search_fp32_keep(list(shares), share_alone, lambda kept: len(kept) == 5, group_size=2)
    assert search.kept == 5 and sorted(search.ranking) == sorted(shares) and search.group_shares == []


def test_a_group_size_below_one_is_refused():
    with pytest.raises(ValueError, match=r"^group_size: expected at least 1, found 0$"):
        search_fp32_keep(["a"], lambda names: 1.0, lambda kept: True, group_size=0)

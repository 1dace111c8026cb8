"""Which int8 nodes to keep fp32: a best-first search over groups of nodes, against a budget.

The question the int8 pass asks: the shortest list of nodes that, kept fp32, brings the whole graph
within its budget. Ranking every node by its error alone (one graph per node) answers it, but costs
one session and frames per node: for rtvla-small's 97 matrices on the AVX2 EPYC that was most of
the int8 derivation in a cold demo (263.6 s), although only 5 of them end up kept. With this search
the whole pass took 76.2 s against the full sweep's 107.8 s (both with candidates as graph files;
benchmarks/sensitivity_search.py), keeping 5 nodes either way, 4 of them the same.

The search measures groups first and splits only what may hold the next-ranked node:

    candidates, in graph order  -> groups of GROUP_SIZE consecutive nodes, each measured alone
                                   (only its nodes int8, the rest fp32)
    rank the next node:            pop the group with the largest share of the budget; a single node
                                   is ranked; a larger group is split in halves, each measured, pushed
    find the keep length k:        k = 1, 2, 3, 4, 5, 7, 9, 12, ... (each a quarter more) until keeping
                                   ranking[:k] fp32 passes on the whole graph (ranking as many nodes
                                   as k needs), then the smallest passing k by bisection between the
                                   last failing and the first passing

Why it ranks nearly what the full sweep ranks: errors grow with the nodes at int8 (a group's share is at
least about its worst member's), so a group whose share is below the next ranked node's rarely holds
a node above it. Where it does (errors of a group's members can cancel), that node is ranked later
than the full sweep would, and the keep length grows; the budget still holds, because the keep
length is checked on the whole graph. GROUP_SIZE = 1 is the full sweep: every node measured alone.

Why k grows by a quarter and not by doubling: each node ranked past the answer costs splits, and
the nodes past it are the least sensitive, whose groups (their errors summed) outrank every one
of them alone, so ranking even one of them splits many groups. Doubling ranks up to twice the
answer; a quarter at most 25% more, for a few more whole-graph checks (one per step).
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field
from typing import Callable

# 97 candidates on rtvla-small: 13 groups, then 2 x log2(8) = 6 measurements per ranked node at most.
GROUP_SIZE = 8


@dataclass
class KeepSearch:
    ranking: list[str]  # nodes measured alone, in the order they were ranked; the first `kept` stay fp32
    kept: int
    node_shares: dict[str, float]  # measured with only this node int8
    group_shares: list[tuple[list[str], float]]  # groups never split, measured with only their nodes int8
    evaluations: dict[str, int] = field(default_factory=dict)  # {"groups_alone": n, "whole_graph": m}


def search_fp32_keep(candidates: list[str], share_alone: Callable[[list[str]], float],
                     meets_budget: Callable[[list[str]], bool], group_size: int = GROUP_SIZE) -> KeepSearch:
    """The nodes to keep fp32, given that every node int8 is known to be over budget.

    share_alone(names): the budget share (1 = at the bound) with only `names` int8, the rest fp32.
    meets_budget(kept): whether the whole graph is within budget with `kept` fp32, the rest int8.
    """
    if group_size < 1:
        raise ValueError(f"group_size: expected at least 1, found {group_size}")
    counts = {"groups_alone": 0, "whole_graph": 0}
    order = itertools.count()  # ties pop in graph order
    heap: list[tuple[float, int, list[str]]] = []

    def push(names: list[str]) -> None:
        counts["groups_alone"] += 1
        heapq.heappush(heap, (-share_alone(names), next(order), names))

    for start in range(0, len(candidates), group_size):
        push(candidates[start:start + group_size])
    ranking: list[str] = []
    node_shares: dict[str, float] = {}

    def rank_until(length: int) -> None:
        while len(ranking) < length and heap:
            negative_share, _, names = heapq.heappop(heap)
            if len(names) == 1:
                ranking.append(names[0])
                node_shares[names[0]] = -negative_share
            else:
                half = len(names) // 2
                push(names[:half])
                push(names[half:])

    def passes(k: int) -> bool:
        counts["whole_graph"] += 1
        return meets_budget(ranking[:k])

    failing, k = 0, 1  # keeping 0 (all int8) is known to fail
    while True:
        rank_until(k)
        k = min(k, len(ranking))
        if k == len(candidates) or passes(k):  # every node fp32 is the fp32 graph: within any budget
            break
        failing, k = k, k + -(-k // 4)
    while k - failing > 1:  # invariant: keeping `failing` fails, keeping `k` passes
        middle = (failing + k) // 2
        if passes(middle):
            k = middle
        else:
            failing = middle
    groups = sorted(((names, -negative_share) for negative_share, _, names in heap), key=lambda g: -g[1])
    return KeepSearch(ranking, k, node_shares, groups, counts)

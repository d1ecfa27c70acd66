"""The planning of the structured block solve (``bondgraph.codegen.blocksolve``, issue 9).

``_merge_groups`` keeps its group-edge counts across merges and ``elimination``
caches each column's pivot key (both for speed on the 56-DOF robot).  They must
choose exactly what the straightforward algorithms choose, ties included (the
generated code depends on it), so the reference here is the straightforward
form, kept in this file as the oracle: the edge table recomputed after every
merge, and the pivot found by a ``min`` over the whole stage with every key
recomputed.  On random small inputs (hypothesis) the outputs must be identical
(no tolerance: they are integers, names and lists).
"""
from __future__ import annotations

import random

import networkx as nx
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from bondgraph.codegen import blocksolve


# ------------------------------------------------------------------ the oracle
def reference_merge_groups(key: dict, deps: dict, seeds: set) -> dict:
    parent: dict = {}

    def find(g):
        while parent.get(g, g) != g:
            g = parent[g]
        return g

    seeded = {key[v] for v in seeds}
    changed = True
    while changed:
        changed = False
        edges: dict = {}
        for v, used in deps.items():
            gv = find(key[v])
            for a in used:
                ga = find(key[a])
                if ga != gv:
                    edges.setdefault(gv, {}).setdefault(ga, 0)
                    edges[gv][ga] += 1
                    edges.setdefault(ga, {}).setdefault(gv, 0)
                    edges[ga][gv] += 1
        for g in sorted(edges):
            if g in seeded or find(g) != g:
                continue
            cands = [(n, h) for h, n in edges[g].items() if find(h) in seeded]
            if not cands:
                continue
            _n, h = max(cands, key=lambda c: (c[0], c[1]))
            parent[g] = find(h)
            changed = True
            break
    return {v: find(g) for v, g in key.items()}


def reference_fill(k, p, rows, cols):
    right = rows[p]
    n = 0
    for i in cols[k]:
        if i != p:
            ri = rows[i]
            n += sum(1 for j in right if j != k and j not in ri)
    return n


def reference_elimination(res_masks, group, least_fill, min_fill_stage):
    n = len(res_masks)
    order = blocksolve.group_order(res_masks, group) if group is not None else None
    rows = {i: set(blocksolve._bits(m)) for i, m in enumerate(res_masks)}
    if all(i in rows[i] for i in range(n)):
        row_of = list(range(n))
    else:
        bg = nx.Graph()   # integer nodes (rows 0..n-1, columns n..2n-1), as in the module
        bg.add_nodes_from(range(2 * n))
        for i, cs in rows.items():
            bg.add_edges_from((i, n + k) for k in cs)
        match = nx.bipartite.maximum_matching(bg, top_nodes=range(n))
        if sum(1 for k in range(n) if n + k in match) < n:
            return None
        row_of = [match[n + k] for k in range(n)]
    cols: dict = {k: set() for k in range(n)}
    for i, cs in rows.items():
        for k in cs:
            cols[k].add(i)
    if order is None:
        stages = [set(range(n))]
    else:
        rank = {gname: r for r, gname in enumerate(order)}
        stages = [set() for _ in order]
        for k in range(n):
            stages[rank[group[k]]].add(k)
    steps, flops = [], 0
    for stage in stages:
        while stage:
            if least_fill and len(stage) <= min_fill_stage:
                k = min(stage, key=lambda c: (reference_fill(c, row_of[c], rows, cols),
                                              (len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c))
            else:
                k = min(stage, key=lambda c: ((len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c))
            stage.discard(k)
            p = row_of[k]
            below = sorted(cols[k] - {p})
            right = sorted(rows[p] - {k})
            for i in below:
                ri = rows[i]
                ri.discard(k)
                for j in right:
                    if j not in ri:
                        ri.add(j)
                        cols[j].add(i)
            for j in right:
                cols[j].discard(p)
            del rows[p]
            del cols[k]
            steps.append((p, k, below, right))
            flops += len(below) * (2 * len(right) + 3) + 2 * len(right) + 1
    return steps, flops


# ------------------------------------------------------------------ inputs
@st.composite
def grouped_dependencies(draw):
    nv = draw(st.integers(1, 24))
    ng = draw(st.integers(1, 9))
    names = [f"g{i}" for i in range(ng)]
    key = {f"v{i}": draw(st.sampled_from(names)) for i in range(nv)}
    variables = list(key)
    deps = {v: sorted(set(draw(st.lists(st.sampled_from(variables), max_size=4)))) for v in variables}
    seeds = set(draw(st.lists(st.sampled_from(variables), max_size=nv)))
    return key, deps, seeds


@st.composite
def sparse_patterns(draw):
    n = draw(st.integers(1, 14))
    diagonal = draw(st.booleans())
    masks = []
    for i in range(n):
        bits = draw(st.lists(st.integers(0, n - 1), max_size=4))
        m = sum(1 << b for b in set(bits))
        if diagonal:
            m |= 1 << i
        masks.append(m)
    group = None
    if draw(st.booleans()):
        ng = draw(st.integers(1, 5))
        group = [f"g{draw(st.integers(0, ng - 1))}" for _ in range(n)]
    return masks, group


@st.composite
def chain_patterns(draw):
    """Block-tridiagonal patterns with random holes and random groups (forests of groups, so
    the staged order and fill inside each parent are exercised)."""
    ng = draw(st.integers(2, 6))
    per = [draw(st.integers(1, 3)) for _ in range(ng)]
    group = [f"g{g}" for g, c in enumerate(per) for _ in range(c)]
    n = len(group)
    gi = [int(g[1:]) for g in group]
    masks = []
    for i in range(n):
        m = 1 << i
        for k in range(n):
            if abs(gi[i] - gi[k]) <= 1 and draw(st.booleans()):
                m |= 1 << k
        masks.append(m)
    return masks, group


SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------ tests
@SETTINGS
@given(grouped_dependencies())
def test_merge_groups_matches_the_reference(case):
    key, deps, seeds = case
    assert blocksolve._merge_groups(dict(key), deps, set(seeds)) == reference_merge_groups(key, deps, seeds)


@SETTINGS
@given(st.one_of(sparse_patterns(), chain_patterns()), st.booleans(), st.sampled_from([1, 3, 200]))
def test_elimination_matches_the_reference(pattern, least_fill, min_fill_stage):
    masks, group = pattern
    saved = blocksolve.MIN_FILL_STAGE
    blocksolve.MIN_FILL_STAGE = min_fill_stage   # small values: the switch from Markowitz to least fill
    try:
        got = blocksolve.elimination(list(masks), None if group is None else list(group), least_fill)
    finally:
        blocksolve.MIN_FILL_STAGE = saved
    assert got == reference_elimination(masks, group, least_fill, min_fill_stage)


@pytest.mark.parametrize("least_fill", [True, False])
def test_elimination_of_a_dense_matrix_matches_the_reference(least_fill):
    # every key ties on fill and Markowitz count: the order is decided by the column index alone
    masks = [(1 << 6) - 1] * 6
    assert blocksolve.elimination(masks, None, least_fill) == reference_elimination(masks, None, least_fill, 200)


@pytest.mark.parametrize("least_fill", [True, False])
def test_elimination_matches_the_reference_on_larger_random_patterns(least_fill):
    # larger and denser than the hypothesis cases (there a stale key rarely changes the choice);
    # a fixed seed, so that a failure is reproducible
    rng = random.Random(20261215)
    for _ in range(400):
        n = rng.randint(2, 18)
        masks = [(1 << i) * rng.randint(0, 1) | sum(1 << b for b in {rng.randrange(n) for _ in range(rng.randint(1, 6))})
                 for i in range(n)]
        group = None if rng.random() < 0.5 else [f"g{rng.randint(0, 3)}" for _ in range(n)]
        got = blocksolve.elimination(list(masks), None if group is None else list(group), least_fill)
        assert got == reference_elimination(masks, group, least_fill, blocksolve.MIN_FILL_STAGE), masks


def test_merge_groups_matches_the_reference_on_larger_random_inputs():
    rng = random.Random(20261216)
    for _ in range(300):
        nv, ng = rng.randint(2, 60), rng.randint(2, 20)
        key = {f"v{i}": f"g{rng.randrange(ng)}" for i in range(nv)}
        variables = list(key)
        deps = {v: sorted({rng.choice(variables) for _ in range(rng.randint(0, 3))}) for v in variables}
        seeds = {v for v in variables if rng.random() < 0.15}
        assert blocksolve._merge_groups(dict(key), deps, set(seeds)) == reference_merge_groups(key, deps, seeds)

"""The root of the groups' elimination order and the group size (``blocksolve``, issue 9).

References and tolerances:

* :func:`blocksolve.group_orders`: each order is a post-order of every tree of
  the groups' coupling graph (built here independently from the row
  patterns) towards one root: every group comes after each neighbour that is
  further from that root; the first order is :func:`blocksolve.group_order`'s
  (the centre); the roots tried include every leaf of a small tree;
* along a chain of links the elimination from the free end to the base (the
  articulated-body direction) is cheaper than from the centre, which
  eliminates half the chain the other way: the order taken must be rooted at
  the base link's group and cost at most 0.8x the centre's flops (the count
  of :func:`blocksolve.elimination`, exact integers);
* the structured solve with the order taken gives the dense solve's
  derivatives at random states of a chain and of random trees, 1e-12 relative
  to the largest derivative (NumPy backend), and the Lagrange reference's
  accelerations, 1e-9;
* the group size: the smallest of :data:`blocksolve.CLUSTER_SIZES` whose
  estimate is within :data:`blocksolve.CLUSTER_SLACK` of the cheapest, the
  estimates recomputed here from :func:`blocksolve.local_block` and
  :func:`blocksolve.best_elimination`.
"""
from __future__ import annotations

import random

import networkx as nx
import pytest

from bondgraph import compile_model, crosscheck
from bondgraph.codegen import blocksolve
from bondgraph.reference import LagrangeModel, random_chain

from test_block_solve import TOL, _compare, _numpy, chain_model, tree_model


def _tree_pattern(rng: random.Random, n_groups: int):
    """Row masks and column groups of a matrix coupled along a random tree of groups."""
    parent = [None] + [rng.randrange(g) for g in range(1, n_groups)]
    size = [rng.randint(1, 3) for _ in range(n_groups)]
    cols: list = []
    for g in range(n_groups):
        cols.append(list(range(sum(size[:g]), sum(size[:g + 1]))))
    group = [f"g{g}" for g in range(n_groups) for _ in range(size[g])]
    masks = []
    for g in range(n_groups):
        for r in cols[g]:
            m = 1 << r
            for h in [parent[g]] + [c for c in range(n_groups) if parent[c] == g]:
                if h is not None and rng.random() < 0.8:
                    m |= 1 << rng.choice(cols[h])
            masks.append(m)
    return masks, group


def _coupling(masks, group):
    g = nx.Graph()
    g.add_nodes_from(set(group))
    for i, m in enumerate(masks):
        for k in range(len(masks)):
            if m >> k & 1 and group[i] != group[k]:
                g.add_edge(group[i], group[k])
    return g


def test_group_orders_are_post_orders_towards_their_roots():
    rng = random.Random(20261215)
    for _ in range(60):
        masks, group = _tree_pattern(rng, rng.randint(2, 9))
        g = _coupling(masks, group)
        orders = blocksolve.group_orders(masks, group)
        assert orders and orders[0] == blocksolve.group_order(masks, group)
        roots_seen = set()
        for order in orders:
            assert sorted(order) == sorted(set(group))
            rank = {x: i for i, x in enumerate(order)}
            for comp in nx.connected_components(g):
                root = max(comp, key=rank.__getitem__)   # a post-order ends on its root
                roots_seen.add(root)
                dist = nx.single_source_shortest_path_length(g.subgraph(comp), root)
                for u, v in g.subgraph(comp).edges:
                    child, par = (u, v) if dist[u] > dist[v] else (v, u)
                    assert rank[child] < rank[par], (order, root, child, par)
        if nx.is_connected(g) and g.number_of_nodes() <= blocksolve.ROOT_CANDIDATES - 1:
            leaves = {x for x in g if g.degree(x) <= 1}
            assert leaves <= roots_seen


def test_a_cycle_of_groups_has_no_tree_orders():
    masks = [0b011 | 0b100, 0b011 | 0b100, 0b111]
    assert blocksolve.group_orders(masks, ["a", "b", "c"]) == []
    (got,) = blocksolve.best_elimination(masks, ["a", "b", "c"])
    assert (got[1], got[0]) == blocksolve.elimination(masks, ["a", "b", "c"])


def test_a_chain_is_eliminated_from_its_free_end_to_its_base():
    system = compile_model(chain_model(12, 5))
    (b,) = [b for b in system.blocks if b.linear]
    blk, groups = blocksolve.local_block(b)
    assert groups == 12
    base = blk.groups[blk.tears.index(next(t for t in blk.tears if "link1.joint" in str(t)))]
    centre = blocksolve.elimination(blk.res_masks, blk.groups)[1]
    flops, steps, order = blocksolve.best_elimination(blk.res_masks, blk.groups)[0]
    assert order[-1] == base and order[0] == "link12"
    assert flops <= 0.8 * centre, (flops, centre)
    # the steps are those of that order: every column once, group by group in the order
    assert sorted(k for _p, k, _b, _r in steps) == list(range(blk.size))
    ranks = [order.index(blk.groups[k]) for _p, k, _b, _r in steps]
    assert ranks == sorted(ranks)


def test_the_structured_plan_of_a_chain_is_rooted_at_its_base_and_matches_dense(monkeypatch):
    system = compile_model(chain_model(10, 8))
    structured, plans = _numpy(system, "structured", monkeypatch)
    (plan,) = [p for p in plans if p is not None]
    blk = plan.block
    last = blk.groups[plan.steps[-1][1]]
    first_joint = blk.groups[next(k for k, t in enumerate(blk.tears) if "link1.joint" in str(t))]
    assert last == first_joint
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, 3) < TOL


@pytest.mark.parametrize("n, seed", [(6, 2), (8, 8), (8, 10)])
def test_structured_solve_of_random_trees_with_the_cheapest_root(monkeypatch, n, seed):
    # one group per joint, so that the root matters (these trees: the centre's order costs more)
    monkeypatch.setattr(blocksolve, "CLUSTER_SIZES", (1,))
    table = random_chain(n, seed, tree=True)
    system = compile_model(tree_model(table))
    structured, plans = _numpy(system, "structured", monkeypatch)
    plan = next(p for p in plans if p is not None)
    blk = plan.block
    flops, steps, order = blocksolve.best_elimination(blk.res_masks, blk.groups)[0]
    assert flops < blocksolve.elimination(blk.res_masks, blk.groups)[1]
    assert order != blocksolve.group_order(blk.res_masks, blk.groups)
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, seed) < TOL
    fig = crosscheck.pointwise(system, LagrangeModel.from_dict(table), n_points=20, seed=seed, backend="numpy")
    assert fig["qdd_rel"] < 1e-9, fig


def test_the_group_size_is_the_smallest_within_the_slack(monkeypatch):
    system = compile_model(chain_model(16, 2))
    (b,) = [b for b in system.blocks if b.linear]
    blocksolve.know_parameters(system)
    monkeypatch.setattr(blocksolve, "MODE", "structured")
    for slack in (1.0, 1.3, 10.0):
        monkeypatch.setattr(blocksolve, "CLUSTER_SLACK", slack)
        costs = {}
        for size in blocksolve.CLUSTER_SIZES:
            blk, _ = blocksolve.local_block(b, size, structure_only=True)
            if blk is not None:
                costs[size] = blocksolve._tangent_cost(blk) + \
                    blocksolve.best_elimination(blk.res_masks, blk.groups, least_fill=False)[0][0]
        want = min(s for s, c in costs.items() if c <= slack * min(costs.values()))
        b.__dict__.pop("_plan", None)
        plan = blocksolve.plan_for(b)
        assert plan is not None and plan.cluster == want, (slack, costs, plan and plan.cluster)
    assert min(costs) == min(blocksolve.CLUSTER_SIZES)   # slack 10: the smallest groups


def test_the_first_pass_prints_no_products_by_zero(monkeypatch):
    """At tears = 0 the tears' terms are dropped before printing (``ZERO_FOLD``): the structured C
    has no ``0.0*x`` (which gcc must execute), and still gives the dense solve's derivatives."""
    import re
    import shutil

    from bondgraph.codegen.c import compile_c_model, generate_c

    monkeypatch.setattr(blocksolve, "MODE", "structured")
    system = compile_model(chain_model(5, 3))
    assert any(blocksolve.plan_for(b) for b in system.blocks if b.linear)
    src = generate_c(system, jacobian=False)
    assert "static sparse LU" in src
    assert not re.findall(r"(?<![\w.])0\.0\*|\*0\.0(?![\d.eE])", src)
    if shutil.which("gcc") is None:
        return
    structured = compile_c_model(system)
    dense, _ = _numpy(system, "dense", monkeypatch)
    assert _compare(system, structured, dense, 6) < TOL

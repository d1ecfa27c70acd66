"""Structure-exploiting solve of large affine torn blocks (issue 9).

The default tearing of :func:`bondgraph.equations.make_block` keeps as few
tears as it can: for a mechanism, one joint acceleration per joint.  The
Newton matrix over those tears is the joint-space inertia matrix, dense for
a chain, and it is built from one tangent sweep per tear over the whole
block and solved by dense LU: O(N^2) per right-hand side.

Here the same block is torn again *locally*:

1. its variables are grouped by component instance (the element path of the
   equation that computes them, without its last component; a virtual
   source named after its junction, ``j.v``, goes with ``j``), and groups
   that hold none of the default tears are merged into a neighbour that does,
   so that, for a mechanism, one group is one joint with its body;
2. every variable that an equation of *another* group reads becomes a tear
   (with the residual tears and, inside each group, the greedy tears of the
   cycles left);
3. then every inner variable depends only on the tears of its own group and
   of the groups next to it, so the Newton matrix over the local tears is
   sparse with the block graph's structure (block-tridiagonal for a chain):
   the forward-mode tangents (:func:`bondgraph.codegen.python.emit_tangents`,
   one per structural nonzero of each variable's mask) cost O(size);
4. it is solved by a sparse LU whose elimination order is fixed when the code
   is generated (Markowitz, minimum fill; on a tree of groups, leaves to root,
   without fill-in — the articulated-body recursion — towards the cheapest of
   several roots, :func:`best_elimination`: for a chain its base, not its
   centre), printed as straight-line code over the nonzeros.  Each multiplier is checked at run time; when one
   is not finite or exceeds :data:`MAX_MULTIPLIER` (a zero or tiny pivot of the
   static order), the same matrix is solved by dense LU with partial pivoting
   instead, so no nonsingular block is refused.

Block pivoting (:data:`PIVOTING` = "block", not the default; issue 9): a static
scalar order cannot be numerically safe in general (the 56-DOF robot's pivots
vanish at rest).  :func:`block_elimination` keeps static only the pivots that
are constants of magnitude about 1 (substitutions by equations of coefficient
+-1, as the tearing does; first for every group, then inside each group's
stage), and eliminates each group's other tears together as one small dense
diagonal block, factored at run time with partial pivoting (``bg_block_solve``
in bg_linalg.h, :func:`block_solve` in NumPy), its Schur complement going onto
the neighbouring groups' tears, groups leaves to root (minimum degree where
their coupling graph is not a forest).  The elimination is replayed at the
initial point: a block singular there keeps its regular part and hands the
rest on; a plan with a block whose pivot ratio there exceeds
:data:`SAFE_RATIO` is refused (the 56-DOF robot: the dense solve is kept).
``PIVOTING = "static"`` (the default, environment variable
``BONDGRAPH_BLOCK_PIVOTING``) is the scalar order of :func:`elimination` with
:func:`_safe_order`, as before.

The solution is the exact solution of the same affine equations (no element
is added), so only rounding differs from the dense solve.  The structured
form is used only when its estimated cost (tangent terms plus elimination
flops) is below :data:`GAIN` times that of the dense form; ``MODE`` (or the
environment variable ``BONDGRAPH_BLOCK_SOLVE``: ``auto``, ``dense``,
``structured``) overrides the choice.  It serves the derivative, output and
variable programs; the implicit form (``mass_matrix``) and the symbolic
Jacobian keep the default tears.

In C (:func:`emit_c`) the solve is written as single statements at function
scope, so that a chunked function (``c._function``) may be cut anywhere in it;
there it is used only below :data:`CHUNKED_GAIN` of the dense cost.
"""
from __future__ import annotations

import gc
import heapq
import os
from dataclasses import dataclass

import re

import networkx as nx
import sympy as sp

__all__ = ["Plan", "plan_for", "local_block", "MODE"]

#: "auto" (by estimated cost), "dense" (never) or "structured" (whenever the block allows it)
MODE = os.environ.get("BONDGRAPH_BLOCK_SOLVE", "auto")
#: elimination stages up to this many columns choose pivots by least fill (else Markowitz's count)
MIN_FILL_STAGE = 200
#: linear blocks with fewer default tears keep the dense solve
MIN_TEARS = 3
#: group sizes tried (neighbouring instance groups merged, see _cluster); the cheapest is kept
CLUSTER_SIZES = (1, 2, 4, 6)
#: the group size taken is the smallest whose estimated cost (tangent terms and elimination
#: flops) is within this factor of the cheapest: the estimate counts no code, and one small
#: group's code is a short loop body that template.py repeats from the instruction cache (chain
#: N = 64, docs/benchmarks.md "Chains, third session": groups of 2 links estimated 0.5 % dearer
#: than groups of 4, 6.5 M against 7.0 M instructions for 20 calls, 0.62 against 0.93 MB of
#: machine code, 28.6 against 33-34 us per call)
CLUSTER_SLACK = 1.05
#: the structured form is used when its estimated cost is below GAIN x the dense one
GAIN = 0.95
#: in a chunked C function the dense form is a compact loop over the tangents (``flat_linear_block``):
#: there the structured one must be below CHUNKED_GAIN x its estimated cost (chain N = 16: 0.88,
#: 13.6 us against 11.8 dense; N = 32: 0.41, 29.8 against 44.5)
CHUNKED_GAIN = 0.75
#: a multiplier above this (or not finite) sends the block to the dense fallback
MAX_MULTIPLIER = 1e12
#: the smaller structured C code (no +-1 products, no copies, no dead second pass); False: the
#: plain form, for the line counts of docs/benchmarks.md only
SHRINK = True
#: the structured C solve's first pass (tears = 0) and residuals are printed with the tears
#: substituted by 0 and simplified (no ``0.0*x`` products, no ``x + 0.0``); False: the tears'
#: names replaced by ``0.0`` in the printed text, as before
ZERO_FOLD = True
#: local tear counts above this get no dense fallback (its matrix would not fit): a failed pivot is an error
MAX_FALLBACK = 1200


@dataclass(eq=False)
class Plan:
    """A locally torn block and the static elimination order of its Newton matrix.

    ``block`` is a :class:`~bondgraph.equations.Block` over the same variables
    and equations as the default one.  ``steps`` lists ``(row, col, rows
    below, cols right)`` per pivot: the structural nonzeros the elimination
    touches (fill included).  ``groups`` is the number of instance groups.
    """

    block: object
    steps: list
    groups: int
    cost: int
    dense_cost: int


def _instance_groups(mem: dict) -> dict:
    """Variable -> group key: the instance path of the element whose equation computes it."""
    origins = {eq.origin for eq in mem.values()}
    key = {}
    for v, eq in mem.items():
        path = eq.origin or ""
        while "." in path and path.rsplit(".", 1)[0] in origins:
            path = path.rsplit(".", 1)[0]
        key[v] = path.rsplit(".", 1)[0] if "." in path else path
    return key


def _merge_groups(key: dict, deps: dict, seeds: set) -> dict:
    """Merge groups holding no seed variable into the neighbour they share most edges with.

    One merge at a time: the first unseeded group (in sorted order) with a seeded neighbour
    goes into the seeded neighbour it shares most dependencies with (ties: the greatest
    name).  The edge counts between the current groups are kept and summed on each merge,
    and the unseeded groups with a seeded neighbour wait in a heap (a group, once such,
    stays such until merged, since seeded groups are never merged away)."""
    parent: dict = {}

    def find(g):
        while parent.get(g, g) != g:
            g = parent[g]
        return g

    seeded = {key[v] for v in seeds}
    edges: dict = {}
    for v, used in deps.items():
        gv = key[v]
        for a in used:
            ga = key[a]
            if ga != gv:
                ev = edges.setdefault(gv, {})
                ev[ga] = ev.get(ga, 0) + 1
                ea = edges.setdefault(ga, {})
                ea[gv] = ea.get(gv, 0) + 1
    ready = [g for g, nb in edges.items() if g not in seeded and any(h in seeded for h in nb)]
    heapq.heapify(ready)
    queued = set(ready)
    while ready:
        g = heapq.heappop(ready)
        nb = edges.pop(g)
        _n, h = max((n, x) for x, n in nb.items() if x in seeded)
        parent[g] = h
        eh = edges[h]
        del eh[g]
        for x, n in nb.items():
            if x == h:
                continue
            ex = edges[x]
            del ex[g]
            ex[h] = ex.get(h, 0) + n
            eh[x] = eh.get(x, 0) + n
            if x not in seeded and x not in queued:
                queued.add(x)
                heapq.heappush(ready, x)
    return {v: find(g) for v, g in key.items()}


def _cluster(key: list, deps: list, size: int) -> list:
    """Coarser groups: up to ``size`` neighbouring groups of a forest of groups become one
    (each tree from its centre, breadth first); ``key`` unchanged for size 1 or no forest."""
    if size <= 1:
        return key
    g = nx.Graph()
    g.add_nodes_from(sorted(set(key), key=str))
    for v, used in enumerate(deps):
        for a in used:
            if key[a] != key[v]:
                g.add_edge(key[a], key[v])
    if not nx.is_forest(g):
        return key
    cluster: dict = {}
    count: dict = {}
    for comp in sorted(nx.connected_components(g), key=lambda c: min(map(str, c))):
        tree = g.subgraph(comp)
        root = min(nx.center(tree), key=str)
        cluster[root] = root
        count[root] = 1
        for parent, child in nx.bfs_edges(tree, root, sort_neighbors=lambda ns: sorted(ns, key=str)):
            c = cluster[parent]
            if count[c] < size:
                cluster[child] = c
                count[c] += 1
            else:
                cluster[child] = child
                count[child] = 1
    return [cluster[gk] for gk in key]


def _prepare(b):
    """Block ``b`` as integers (cached), or None: (members, variables, dependencies by index,
    residual flags, instance group by index)."""
    if getattr(b, "_prepared", None) is None:
        mem = getattr(b, "members", None)
        if not mem:
            return None
        order = list(b.tears) + [a.symbol for a in b.inner]
        idx = {v: i for i, v in enumerate(order)}
        deps = [sorted(idx[a] for a in mem[v].expr.free_symbols if a in idx) for v in order]
        key = _merge_groups(_instance_groups(mem), {v: [order[a] for a in deps[i]] for i, v in enumerate(order)},
                            set(b.tears))
        # partials that are +-1 (copies and sign changes: free in compiled code) do not count as work
        unit = set()
        for v, parts in list(zip([a.symbol for a in b.inner], b.partials)) + list(zip(b.tears, b.res_partials)):
            for a, d in parts:
                if d.is_Number and abs(d) == 1:
                    unit.add((idx[v], idx[a]))
        b._prepared = (mem, order, deps, [mem[v].kind == "residual" for v in order], [key[v] for v in order], unit)
    return b._prepared


def _priority(name: str, indeg: int, outdeg: int) -> tuple:
    return (name.startswith("der("), name.startswith("dot("), indeg * outdeg)


def _cycles(nodes: list, succ: list, is_tear: list) -> list[list[int]]:
    """The cyclic strongly connected components among ``nodes`` (Tarjan, iterative; torn nodes skipped)."""
    inside = set(nodes)
    index: dict = {}
    low: dict = {}
    on: set = set()
    stack: list = []
    out = []
    counter = 0
    for root in nodes:
        if root in index:
            continue
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        it = [(root, iter(succ[root]))]
        while it:
            v, children = it[-1]
            advanced = False
            for w in children:
                if is_tear[w] or w not in inside:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    it.append((w, iter(succ[w])))
                    advanced = True
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            if advanced:
                continue
            it.pop()
            if it:
                u = it[-1][0]
                low[u] = min(low[u], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1 or any(x == v for x in succ[v] if not is_tear[x]):
                    out.append(sorted(comp))
    return out


def _local_tears(order: list, deps: list, residual: list, key: list) -> tuple[list[int], list[int]]:
    """(tears, inner order) by index: residuals, every variable read across groups, then the
    greedy tears of the cycles left inside each group (as ``make_block`` tears a block)."""
    n = len(order)
    tears = [i for i in range(n) if residual[i]]
    is_tear = [False] * n
    for i in tears:
        is_tear[i] = True
    for v in range(n):
        for a in deps[v]:
            if key[a] != key[v] and not is_tear[a]:
                is_tear[a] = True
    tears += [i for i in range(n) if is_tear[i] and not residual[i]]
    succ: list = [[] for _ in range(n)]
    for v in range(n):
        if not is_tear[v]:
            for a in deps[v]:
                if not is_tear[a]:
                    succ[a].append(v)
    work = [[i for i in range(n) if not is_tear[i]]]
    while work:
        nodes = work.pop()
        for comp in _cycles(nodes, succ, is_tear):
            live = set(comp)
            indeg = {i: 0 for i in comp}
            outdeg = {i: 0 for i in comp}
            for a in comp:
                for v in succ[a]:
                    if v in live:
                        outdeg[a] += 1
                        indeg[v] += 1
            best = max(sorted(comp, key=lambda i: order[i].name),
                       key=lambda i: _priority(order[i].name, indeg[i], outdeg[i]))
            tears.append(best)
            is_tear[best] = True
            work.append([i for i in comp if i != best])
    # inner order: Kahn's algorithm, ties in variable order (deterministic)

    users: list = [[] for _ in range(n)]
    need = [0] * n
    for v in range(n):
        if is_tear[v]:
            continue
        for a in deps[v]:
            if not is_tear[a]:
                users[a].append(v)
                need[v] += 1
    ready = [v for v in range(n) if not is_tear[v] and need[v] == 0]
    heapq.heapify(ready)
    inner = []
    while ready:
        v = heapq.heappop(ready)
        inner.append(v)
        for w in users[v]:
            need[w] -= 1
            if need[w] == 0:
                heapq.heappush(ready, w)
    if len(inner) + len(tears) != n:
        raise AssertionError("internal error: local tearing left a cycle")
    return tears, inner


def local_block(b, size: int = 1, structure_only: bool = False):
    """The block ``b`` torn locally (see the module docstring), or (None, groups) if it cannot be.

    ``size`` > 1 merges up to that many neighbouring groups into one
    (:func:`_cluster`): fewer interface tears, denser groups.  With
    ``structure_only`` the result has only the tears, masks and groups
    (structural masks, no derivatives): enough to estimate the cost.
    """
    from ..equations import Assign, Block, _partial

    prep = _prepare(b)
    if prep is None:
        return None, 0
    mem, order, deps, residual, base, unit = prep
    key = _cluster(base, deps, size)
    ngroups = len(set(key))
    if ngroups < 2:
        return None, ngroups
    tears, inner_order = _local_tears(order, deps, residual, key)
    if structure_only:
        masks = [0] * len(order)
        for k, i in enumerate(tears):
            masks[i] = 1 << k
        terms = 0  # multiply-adds of the tangent code: one per (partial, bit of its variable's mask)
        for v in inner_order:
            m = 0
            for a in deps[v]:
                m |= masks[a]
                if (v, a) not in unit:
                    terms += bin(masks[a]).count("1")
            masks[v] = m
        res_masks = []
        for k, i in enumerate(tears):
            m = masks[i] if not residual[i] else 0
            for a in deps[i]:
                m |= masks[a]
                if (i, a) not in unit:
                    terms += bin(masks[a]).count("1")
            res_masks.append(m)
        blk = Block([order[i] for i in tears], [], [], [], [], {order[v]: masks[v] for v in inner_order},
                    res_masks, True)
        blk.groups = [key[i] for i in tears]
        blk.tangent_terms = terms
        return blk, ngroups
    in_block = set(order)
    known = {a.symbol: p for a, p in zip(b.inner, b.partials)}
    tsyms = [order[i] for i in tears]
    masks: dict = {tv: 1 << k for k, tv in enumerate(tsyms)}

    def parts_of(expr, cached=None):
        if cached is not None:
            parts = cached
        else:
            parts = []
            for a in sorted(expr.free_symbols & in_block, key=lambda s: s.name):
                d = _partial(expr, a)
                if d != 0:
                    parts.append((a, d))
        mask = 0
        for a, _d in parts:
            mask |= masks.get(a, 0)
        return parts, mask

    inner, partials = [], []
    for i in inner_order:
        v = order[i]
        eq = mem[v]
        parts, mask = parts_of(eq.expr, known.get(v))
        inner.append(Assign(v, eq.expr, eq.origin))
        partials.append(parts)
        masks[v] = mask
    residuals, res_partials, res_masks = [], [], []
    for tv in tsyms:
        eq = mem[tv]
        r = tv - eq.expr if eq.kind == "assign" else eq.expr
        parts, mask = parts_of(r)
        if mask == 0:
            return None, ngroups
        residuals.append(r)
        res_partials.append(parts)
        res_masks.append(mask)
    blk = Block(tsyms, inner, residuals, partials, res_partials, masks, res_masks, True, list(b.origins))
    blk.groups = [key[i] for i in tears]
    return blk, ngroups


def _bits(mask: int) -> list[int]:
    out, k = [], 0
    while mask:
        low = mask & -mask
        k = low.bit_length() - 1
        out.append(k)
        mask ^= low
    return out


def _coupling_graph(res_masks: list[int], group: list):
    g = nx.Graph()
    g.add_nodes_from(sorted(set(group), key=str))
    for i, m in enumerate(res_masks):
        for k in _bits(m):
            if group[i] != group[k]:
                g.add_edge(group[i], group[k])
    return g


def group_order(res_masks: list[int], group: list) -> list | None:
    """The groups leaves to root when the groups' coupling graph is a forest (each tree
    rooted at its centre), else None."""
    g = _coupling_graph(res_masks, group)
    if not nx.is_forest(g):
        return None
    order = []
    for comp in sorted(nx.connected_components(g), key=lambda c: min(map(str, c))):
        tree = g.subgraph(comp)
        root = min(nx.center(tree), key=str)
        order.extend(nx.dfs_postorder_nodes(tree, root))
    return order


#: root groups tried per tree of the coupling graph by :func:`group_orders` (its centre, its
#: leaves, its groups of highest degree; at most this many)
ROOT_CANDIDATES = 8


def group_orders(res_masks: list[int], group: list) -> list[list]:
    """Orders leaves to root (as :func:`group_order`) for several roots of each tree; [] if no forest.

    The cost of eliminating a group into its neighbour is not symmetric: along a chain of
    links, eliminating from the free end towards the base (the articulated-body direction:
    a link's 6 wrench components become a function of its parent's 6 acceleration components)
    costs about half as much per link as eliminating from the base outwards (where a link's
    acceleration drags every joint acceleration below it).  The centre, which
    :func:`group_order` takes, does half the chain each way.  Here every tree's candidate
    roots (its centre, then its leaves, then its groups of highest degree, by name, up to
    :data:`ROOT_CANDIDATES`) are tried *together*: order j roots each tree at its j-th
    candidate (its last when it has fewer).  The first order is :func:`group_order`'s.
    """
    g = _coupling_graph(res_masks, group)
    if not nx.is_forest(g):
        return []
    comps = []
    for comp in sorted(nx.connected_components(g), key=lambda c: min(map(str, c))):
        tree = g.subgraph(comp)
        cands = [min(nx.center(tree), key=str)]
        for c in sorted((x for x in tree if tree.degree(x) <= 1), key=str) + \
                sorted(tree, key=lambda x: (-tree.degree(x), str(x))):
            if c not in cands and len(cands) < ROOT_CANDIDATES:
                cands.append(c)
        comps.append((tree, cands))
    orders = []
    for j in range(max(len(c) for _t, c in comps)):
        order = []
        for tree, cands in comps:
            order.extend(nx.dfs_postorder_nodes(tree, cands[min(j, len(cands) - 1)]))
        orders.append(order)
    return orders


def best_elimination(res_masks: list[int], group: list, least_fill: bool = True) -> list:
    """``[(flops, steps, order), ...]`` of :func:`elimination` over :func:`group_orders`, cheapest first.

    Without a forest of groups: the one order :func:`elimination` takes (``order`` None)."""
    out = []
    orders = group_orders(res_masks, group) if group is not None else []
    for j, order in enumerate(orders or [None]):
        el = elimination(res_masks, group, least_fill, order=order) if order is not None else \
            elimination(res_masks, group, least_fill)
        if el is not None:
            out.append((el[1], j, el[0], order))
    out.sort(key=lambda t: (t[0], t[1]))
    return [(f, st, o) for f, _j, st, o in out]


def _fill(k: int, p: int, rows: dict, cols: dict) -> int:
    """New nonzeros that pivoting on (p, k) would create."""
    right = rows[p]
    n = 0
    for i in cols[k]:
        if i != p:
            ri = rows[i]
            n += len(right - ri) - (k in right and k not in ri)
    return n


def elimination(res_masks: list[int], group: list | None = None, least_fill: bool = True,
                forbidden: frozenset | set = frozenset(), order: list | None = None) -> tuple[list, int] | None:
    """Static sparse LU of a matrix with row patterns ``res_masks``: (steps, flops), or None.

    Pivots are the entries of a perfect matching of rows to columns (the
    diagonal when every row holds its own column); the order is Markowitz's
    (least fill first, then least (|column| - 1)(|row| - 1), then by index;
    Markowitz alone in stages above :data:`MIN_FILL_STAGE` columns), group by group
    when ``group`` (the group of each column) is given and the groups form a
    forest: leaves to root, so that the fill stays inside each parent.

    ``forbidden`` (row, column) positions are not taken as pivots while they
    hold their original entry: the matching is repaired around them (each
    column that loses its row takes another by an augmenting path, the rest of
    the matching kept), and a column still matched on one waits until an
    earlier step has modified that entry; None if the order cannot then be
    completed.  With nothing forbidden the result is the order above.  ``order``: the groups
    in this order instead (one of :func:`group_orders`).
    """
    n = len(res_masks)
    if order is None and group is not None:
        order = group_order(res_masks, group)
    rows = {i: set(_bits(m)) for i, m in enumerate(res_masks)}
    if all(i in rows[i] for i in range(n)):
        row_of = list(range(n))
    else:
        # rows are nodes 0..n-1, columns n..2n-1: integer nodes, whose hashes (and so the order
        # of networkx's sets, and the matching) do not change from one process to the next
        bg = nx.Graph()
        left = list(range(n))
        bg.add_nodes_from(left)
        bg.add_nodes_from(range(n, 2 * n))
        for i, cs in rows.items():
            bg.add_edges_from((i, n + k) for k in cs)
        match = nx.bipartite.maximum_matching(bg, top_nodes=left)
        if sum(1 for k in range(n) if n + k in match) < n:
            return None
        row_of = [match[n + k] for k in range(n)]
    if forbidden:
        row_of = _repair_matching(rows, row_of, forbidden)
    # columns whose pivot is a forbidden entry not yet modified: they wait until it is
    pending = {k for k in range(n) if (row_of[k], k) in forbidden}
    waiting: set = set()
    cols: dict = {k: set() for k in range(n)}
    for i, cs in rows.items():
        for k in cs:
            cols[k].add(i)
    remaining = set(range(n))
    if order is None:
        stages = [remaining]
    else:
        rank = {gname: r for r, gname in enumerate(order)}
        stages = [set() for _ in order]
        for k in range(n):
            stages[rank[group[k]]].add(k)
    col_of = {row_of[k]: k for k in range(n)}

    def markowitz(c):
        return ((len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c)

    def fill_first(c):
        return (_fill(c, row_of[c], rows, cols), (len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c)

    # each column's key is cached and recomputed only when the pivot touched its pattern (its
    # rows, its pivot row, or a row of its column); the least key comes from a heap whose stale
    # entries are skipped.  Keys end in the column index: the same choice as a min over the stage
    steps, flops = [], 0
    for stage in stages:
        key_of = None
        while stage:
            want = fill_first if least_fill and len(stage) <= MIN_FILL_STAGE else markowitz
            if want is not key_of:
                key_of = want
                current = {c: key_of(c) for c in stage}
                heap = [v for c, v in current.items() if c not in waiting]
                heapq.heapify(heap)
            while True:
                if not heap:
                    return None  # only columns waiting on a forbidden pivot are left
                top = heap[0]
                k = top[-1]
                if k in stage and current[k] == top and k not in waiting:
                    if k not in pending:
                        break
                    waiting.add(k)
                heapq.heappop(heap)
            heapq.heappop(heap)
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
            remaining.discard(k)
            steps.append((p, k, below, right))
            flops += len(below) * (2 * len(right) + 3) + 2 * len(right) + 1
            # Markowitz's count reads the column's size and its pivot row's; the fill also the
            # rows of the column
            touched = set(right)
            for i in below:
                touched.add(col_of[i])
                if key_of is fill_first:
                    touched.update(rows[i])
            if pending:
                rset = set(right)
                for i in below:
                    c = col_of[i]
                    if c in pending and c in rset:  # its forbidden pivot entry is modified now
                        pending.discard(c)
                        if c in waiting:
                            waiting.discard(c)
                            touched.add(c)
                            current[c] = None
            for c in touched:
                if c in stage and c not in waiting:
                    new = key_of(c)
                    if new != current[c]:
                        current[c] = new
                        heapq.heappush(heap, new)
    return steps, flops


def _repair_matching(rows: dict, row_of: list, forbidden) -> list:
    """``row_of`` with its forbidden (row, column) pairs replaced where an augmenting path allows.

    Each column matched on a forbidden entry is unmatched in turn and takes a
    row by the shortest alternating path over allowed entries (breadth first,
    rows by index); the other pairs stay unless the path moves them.  A column
    without such a path keeps its pair (it then waits, see :func:`elimination`).
    """
    row_of = list(row_of)
    rows_of_col: dict = {}
    for i, cs in rows.items():
        for k in cs:
            rows_of_col.setdefault(k, []).append(i)
    for k in rows_of_col:
        rows_of_col[k].sort()
    for k0 in sorted(k for k in range(len(row_of)) if (row_of[k], k) in forbidden):
        p0 = row_of[k0]
        col_of = {r: c for c, r in enumerate(row_of)}
        del col_of[p0]  # row p0 is free: the path may end there, but not on (p0, k0)
        prev: dict = {}  # row -> the column that reached it
        seen_cols = {k0}
        frontier = [k0]
        end = None
        while frontier and end is None:
            nxt = []
            for c in frontier:
                for i in rows_of_col.get(c, ()):
                    if i in prev or (i, c) in forbidden:
                        continue
                    prev[i] = c
                    if i not in col_of:
                        end = i
                        break
                    c2 = col_of[i]
                    if c2 not in seen_cols:
                        seen_cols.add(c2)
                        nxt.append(c2)
                if end is not None:
                    break
            frontier = nxt
        if end is None:
            continue
        i = end
        while True:  # flip the path: each column on it takes the row that it reached
            c = prev[i]
            old = row_of[c]
            row_of[c] = i
            if c == k0:
                break
            i = old
    return row_of


def _tangent_cost(b) -> int:
    """Multiply-adds of the block's tangent code (one per partial other than +-1 and bit of its
    variable's mask)."""
    if getattr(b, "tangent_terms", None) is not None:
        return b.tangent_terms
    terms = 0
    for parts in list(b.partials) + list(b.res_partials):
        for a, d in parts:
            if not (d.is_Number and abs(d) == 1):
                terms += bin(b.masks.get(a, 0)).count("1")
    return terms


def know_parameters(system) -> None:
    """Give every block of ``system`` a numeric evaluator of the values its partials depend on.

    ``b._point(expr)`` is the value of an expression over values computed
    before the block, at the initial state, default inputs and parameters and
    t = 0 (``None`` where it cannot be evaluated): what :func:`_unsafe_pivots`
    judges the static pivots at.  Values are computed on demand, each once.
    """
    from ..equations import Assign
    from ..model import t as time_symbol

    known: dict = {time_symbol: 0.0}
    for _name, sym, value, _unit in system.parameters:
        try:
            known[sym] = float(value)
        except (TypeError, ValueError):
            continue
    try:
        x0 = system.initial_state(None)
        for st, v in zip(system.states, x0):
            known[st.symbol] = float(v)
    except Exception:  # noqa: BLE001 (an initial state that cannot be computed: judge without states)
        pass
    for _name, sym, default, _unit in system.inputs:
        try:
            known[sym] = float(default)
        except (TypeError, ValueError):
            continue
    exprs = {st.symbol: st.expr for st in system.program if isinstance(st, Assign)}
    block_vars = set()
    for b in system.blocks:
        block_vars.update(b.tears)
        block_vars.update(a.symbol for a in b.inner)

    def value(sym):
        if sym in known:
            return known[sym]
        known[sym] = None  # a cycle or an unknown stays unknown
        e = exprs.get(sym)
        if e is not None and sym not in block_vars:
            known[sym] = point(e)
        return known[sym]

    def point(e):
        if e.is_Number:
            return float(e)
        subs = {}
        for s_ in e.free_symbols:
            v = value(s_)
            if v is None:
                return None
            subs[s_] = v
        try:
            v = complex(e.xreplace(subs))
        except (TypeError, ValueError):
            return None
        return v.real if v.imag == 0 else None

    for b in system.blocks:
        b._point = point


def plan_for(b) -> Plan | None:
    """The structured solve of the linear block ``b``, or None when the dense solve is kept (cached)."""
    if getattr(b, "_plan", False) is not False:
        return b._plan
    b._plan = None
    if MODE == "dense" or not b.linear or b.size < MIN_TEARS:
        return None
    # many small acyclic objects, freed by reference counting: the cyclic collector's
    # traversals of the model's sympy objects would only cost time (as in derive_equations)
    paused = gc.isenabled()
    if paused:
        gc.disable()
    try:
        b._plan = _plan(b)
    finally:
        if paused:
            gc.enable()
    return b._plan


def chunked_plan(b) -> Plan | None:
    """:func:`plan_for` for a block of a chunked C function (see :data:`CHUNKED_GAIN`)."""
    plan = plan_for(b)
    if plan is not None and MODE != "structured" and not plan.cost < CHUNKED_GAIN * plan.dense_cost:
        return None
    return plan


def _plan(b) -> Plan | None:
    costs = []
    for size in CLUSTER_SIZES:  # the cheapest granularity, by the structure alone
        blk, ngroups = local_block(b, size, structure_only=True)
        if blk is None:
            continue
        els = best_elimination(blk.res_masks, blk.groups, least_fill=False)
        if not els:
            continue
        costs.append((_tangent_cost(blk) + els[0][0], size))
    if not costs:
        return None
    # the smallest groups whose estimated cost is within CLUSTER_SLACK of the cheapest
    least = min(c for c, _s in costs)
    best = min(((c, s) for c, s in costs if c <= CLUSTER_SLACK * least), key=lambda t: t[1])
    if PIVOTING == "block":
        return _block_plan(b)
    blk, ngroups = local_block(b, best[1])
    if blk is None:
        return None
    els = best_elimination(blk.res_masks, blk.groups)
    if not els:
        return None
    n = b.size
    # the dense LU is a loop with pivot search and row swaps: about twice the cost per flop
    dense = _tangent_cost(b) + 2 * (2 * n ** 3 // 3 + 2 * n * n)
    blk._point = getattr(b, "_point", None)
    if PIVOTING == "block":
        el = block_elimination(blk.res_masks, blk.groups, _point_rows(blk, None))
        if el is None:
            return None
        steps, flops = el
        cost = _tangent_cost(blk) + flops
        if MODE != "structured" and not cost < GAIN * dense:
            return None
        plan = Plan(blk, steps, ngroups, cost, dense)
        plan.cluster = best[1]
        return plan
    # the cheapest order of the groups (by root) whose static pivots are safe
    for flops, steps, order in els:
        if MODE != "structured" and not _tangent_cost(blk) + flops < GAIN * dense:
            return None
        el = _safe_order(blk, steps, flops, order)
        if el is not None:
            break
    else:
        return None
    steps, flops = el
    cost = _tangent_cost(blk) + flops
    if MODE != "structured" and not cost < GAIN * dense:
        return None
    plan = Plan(blk, steps, ngroups, cost, dense)
    plan.cluster = best[1]
    return plan


#: a pivot whose value at the parameters' defaults is below this (relative to its row) is not trusted
SAFE_PIVOT = 1e-6
#: a pivot changed by earlier steps is unsafe below this of its row (no absolute floor: an
#: articulated inertia of a finger link is 1e-6 of the unit): an exact cancellation
CANCELLED = 1e-10
#: orders tried again with the unsafe pivots found so far forbidden (see :func:`elimination`).
#: 0: a first order with an unsafe pivot is refused (the block keeps the dense solve).  The
#: retried order of the 56-DOF robot (6 rounds) has no pivot near zero at rest, but pivots on
#: finger inertias of 7e-7 next to entries of order 1: its q-double-dot differed from the Lagrange
#: reference by 2.4e-8 (tolerance 1e-9) and its energy run stopped on a "singular" mass matrix at
#: t = 0.76 s (tests/test_robot_crosscheck.py, tests/test_robots.py, slow), while the dense solve
#: passes both.  A retry needs a measure of the order's stability before it is the default.
PIVOT_ROUNDS = 0


def _safe_order(blk, steps: list, flops: int, order: list | None = None) -> tuple[list, int] | None:
    """``(steps, flops)`` of a static order of ``blk`` without unsafe pivots, or None.

    ``steps`` itself when it has none (see :func:`_unsafe_pivots`); else the
    elimination again with the unsafe positions and every entry vanishing at
    the initial point forbidden as pivots, the forbidden set growing with the
    unsafe pivots of each new order, up to :data:`PIVOT_ROUNDS` times (``order``: the groups'
    order ``steps`` was made with).
    """
    forbidden: set = set()
    rows = _point_rows(blk)
    for round_ in range(PIVOT_ROUNDS + 1):
        unsafe = _unsafe_pivots(blk, steps, rows)
        if not unsafe:
            return steps, flops
        if round_ == PIVOT_ROUNDS or forbidden.intersection(unsafe):
            return None  # (a forbidden entry that waited until modified is still unsafe)
        if not forbidden:
            forbidden = _vanishing_entries(rows)
        forbidden.update(unsafe)
        el = elimination(blk.res_masks, blk.groups, forbidden=forbidden, order=order)
        if el is None:
            return None
        steps, flops = el
    return None


def _point_rows(blk, point=False) -> list:
    """The Newton matrix at the initial point: per residual {column: value, or None if unknown}.

    With ``point=None`` only numbers are known: the entries that are constants."""
    if point is False:
        point = getattr(blk, "_point", None)
    index = {tv: k for k, tv in enumerate(blk.tears)}
    cache: dict = {}

    def const(d):
        if d.is_Number:
            return float(d)
        if d not in cache:
            cache[d] = point(d) if point is not None else None
        return cache[d]

    g: dict = {}  # inner symbol -> {tear: value or None}
    for a, parts in zip(blk.inner, blk.partials):
        tan: dict = {}
        for x, d in parts:
            j = index.get(x)
            dv = const(d)
            if j is not None:
                contrib = {j: dv}
            else:
                contrib = {k: (None if dv is None or v is None else dv * v) for k, v in g.get(x, {}).items()}
            for k, v in contrib.items():
                if k in tan:
                    tan[k] = None if tan[k] is None or v is None else tan[k] + v
                else:
                    tan[k] = v
        g[a.symbol] = tan
    rows = []
    for parts in blk.res_partials:
        row: dict = {}
        for x, d in parts:
            j = index.get(x)
            dv = const(d)
            contrib = {j: dv} if j is not None else \
                {k: (None if dv is None or v is None else dv * v) for k, v in g.get(x, {}).items()}
            for k, v in contrib.items():
                row[k] = (None if row[k] is None or v is None else row[k] + v) if k in row else v
        rows.append(row)
    return rows


def _vanishing_entries(rows: list) -> set:
    """(row, column) of the entries of :func:`_point_rows` that are (near) zero there."""
    out = set()
    for i, row in enumerate(rows):
        scale = max((abs(w) for w in row.values() if w is not None), default=0.0)
        out.update((i, k) for k, w in row.items() if w is not None and abs(w) <= SAFE_PIVOT * max(scale, 1.0))
    return out


def _unsafe_pivots(blk, steps, rows: list | None = None) -> list:
    """The pivots of the static order that may vanish while the model runs.

    The order is fixed by the structure alone, so a pivot that is an entry of
    the Newton matrix not changed by earlier eliminations and that depends on
    the state can vanish: an entry of a rotation, ``sin(alpha) sin(q)``, is
    zero at rest, and a joint that stays there (the robot's eyes) would send
    every evaluation to the dense fallback (56-DOF robot: 882 local tears,
    12 ms per call instead of 0.17 ms for the dense solve over its 56 default
    tears).  The matrix is evaluated at the initial point (``blk._point``, see
    :func:`know_parameters`; without it only numbers count; ``rows``: from
    :func:`_point_rows`) and the elimination replayed on it: a pivot not
    changed by earlier steps is unsafe there when unknown or below
    :data:`SAFE_PIVOT` of its row (at least 1); a changed one (a Schur
    complement: an articulated inertia on a tree) when below
    :data:`CANCELLED` of its row, a cancellation (56-DOF robot: one that is 0
    at rest and at random states), and not judged when unknown.
    :func:`_plan` then orders again with such positions forbidden as pivots
    (:func:`elimination`), and refuses the plan (the block keeps the dense
    solve) when no order avoids them.  A state-dependent pivot can still
    cross zero elsewhere: the run-time check then takes the exact dense
    fallback for those evaluations.
    """
    rows = [dict(r) for r in (rows if rows is not None else _point_rows(blk))]
    # the elimination replayed on those values: a modified pivot is judged where it is known
    touched: set = set()
    unsafe = []
    for p, k, below, right in steps:
        rp = rows[p]
        v = rp.get(k, 0.0)
        scale = max((abs(w) for w in rp.values() if w is not None), default=0.0)
        modified = (p, k) in touched
        if v is None:
            if not modified:
                unsafe.append((p, k))
        elif abs(v) <= (CANCELLED * scale if modified else SAFE_PIVOT * max(scale, 1.0)):
            unsafe.append((p, k))
            v = None
        for i in below:
            ri = rows[i]
            a = ri.pop(k, 0.0)
            m = None if a is None or v is None else a / v
            for j in right:
                touched.add((i, j))
                w, u = ri.get(j, 0.0), rp.get(j, 0.0)
                ri[j] = None if m is None or w is None or u is None else w - m * u
    return unsafe


# ------------------------------------------------------------------ emission
_NUMBER = re.compile(r"\d+(?:\.\d*)?(?:e[-+]?\d+)?")
_NAME = re.compile(r"[A-Za-z_]\w*(?:\[\d+\])?")
def emit_solve(plan: Plan, rows: list, res: list[str], emit, prefix: str = "_",
               entry=None, solve_block=None) -> tuple[list[str], list[str], dict]:
    """Straight-line sparse LU of the Newton matrix of ``plan.block``.

    ``rows[i]`` are the (column, expression) entries of row i (from
    ``emit_tangents``), ``res[i]`` the residual values at zero tears;
    ``emit(lhs, rhs)`` writes one assignment to a new local.  Returns the
    names of the solution ``x`` (``J x = r``; the tears are ``-x``) by column
    , the names of the multipliers to check (finite, at most
    :data:`MAX_MULTIPLIER` in magnitude) and the matrix entries
    ``{(row, col): name}`` (for the dense fallback).  Locals are named
    ``<prefix><kind><count>``; ``entry(lhs, rhs)``, when given, writes the
    matrix entries instead of ``emit`` (the C backend also stores them).
    A block step (:func:`block_elimination`) calls ``solve_block(D, C)`` with the texts of
    its diagonal block and of its right-hand columns (the right columns, then the
    right-hand side), which returns the texts of ``D^-1 C`` and the name of a value to check
    (or None).
    """
    cur: dict = {}
    count = [0]
    def new(kind: str) -> str:
        count[0] += 1
        return f"{pre}{kind}{count[0]}"

    pre = prefix
    one = {"1", "1.0", "(1)", "(1.0)"}
    for i, row in enumerate(rows):
        for k, c in row:
            if c.strip() in one:
                cur[(i, k)] = "1.0"
            else:
                nm = new("a")
                if entry is None:
                    emit(nm, c)
                else:
                    nm = entry(nm, c)
                cur[(i, k)] = nm
    orig = dict(cur)
    b = {i: res[i] for i in range(len(rows))}
    inv: dict = {}
    checks: list[str] = []
    blocks: dict = {}  # block step index -> (its solution X by row, the right columns)
    for si, step in enumerate(plan.steps):
        if _is_block_step(step):
            _tag, ps, ks, below, right = step
            dm = [[cur.get((p, k), "0.0") for k in ks] for p in ps]
            cm = [[cur.get((p, j), "0.0") for j in right] + [b[p]] for p in ps]
            xm, check = solve_block(dm, cm)
            if check is not None:
                checks.append(check)
            blocks[si] = xm
            nr = len(right)
            for i in below:
                a_ik = [(c, cur[(i, k)]) for c, k in enumerate(ks) if (i, k) in cur]
                for jj, j in enumerate(right):
                    prods = " + ".join(f"{a}*{xm[c][jj]}" for c, a in a_ik)
                    old = cur.get((i, j))
                    nm = new("u")
                    emit(nm, f"{old} - ({prods})" if old is not None else f"-({prods})")
                    cur[(i, j)] = nm
                prods = " + ".join(f"{a}*{xm[c][nr]}" for c, a in a_ik)
                nm = new("b")
                emit(nm, f"{b[i]} - ({prods})")
                b[i] = nm
            continue
        p, k, below, right = step
        piv = cur.get((p, k))
        if piv is None:
            piv = "0.0"
        if piv == "1.0":
            inv[k] = None
        else:
            nm = new("ip")
            emit(nm, f"1.0/{piv}")
            inv[k] = nm
        checked = False
        for i in below:
            a_ik = cur.get((i, k))
            if a_ik is None:
                continue
            if inv[k] is None:
                lik = a_ik
            else:
                lik = new("l")
                emit(lik, f"{a_ik}*{inv[k]}")
                checks.append(lik)
                checked = True
            for j in right:
                a_kj = cur.get((p, j))
                if a_kj is None:
                    continue
                prod = a_kj if lik == "1.0" else (lik if a_kj == "1.0" else f"{lik}*{a_kj}")
                old = cur.get((i, j))
                nm = new("u")
                emit(nm, f"{old} - {prod}" if old is not None else f"-({prod})")
                cur[(i, j)] = nm
            prod = b[p] if lik == "1.0" else f"{lik}*{b[p]}"
            nm = new("b")
            emit(nm, f"{b[i]} - {prod}")
            b[i] = nm
        if inv[k] is not None and not checked:  # the pivot's inverse is not in a checked multiplier
            checks.append(inv[k])
    x: dict = {}
    for si in reversed(range(len(plan.steps))):
        step = plan.steps[si]
        if _is_block_step(step):
            _tag, ps, ks, below, right = step
            xm = blocks[si]
            nr = len(right)
            for c, k in enumerate(ks):
                s = xm[c][nr] + "".join(f" - {xm[c][jj]}*{x[j]}" for jj, j in enumerate(right))
                nm = new("x")
                emit(nm, s)
                x[k] = nm
            continue
        p, k, below, right = step
        terms = [b[p]]
        for j in right:
            a_kj = cur.get((p, j))
            if a_kj is not None:
                terms.append(f"{x[j]}" if a_kj == "1.0" else f"{a_kj}*{x[j]}")
        s = terms[0] + "".join(f" - {t}" for t in terms[1:])
        nm = new("x")
        emit(nm, f"({s})" if inv[k] is None else f"({s})*{inv[k]}")
        x[k] = nm
    return [x[k] for k in range(len(rows))], checks, orig


def _check_lines(checks: list[str], lang: str, flag: str) -> list[str]:
    """Statements that clear ``flag`` unless every multiplier is finite and at most MAX_MULTIPLIER."""
    lim = repr(MAX_MULTIPLIER)
    out = []
    for k in range(0, len(checks), 16):
        part = checks[k:k + 16]
        if lang == "c":
            out.append(f"{flag} = {flag} && " + " && ".join(f"fabs({c}) <= {lim}" for c in part) + ";")
        else:
            out.append(f"{flag} = {flag} and " + " and ".join(f"abs({c}) <= {lim}" for c in part))
    return out


def emit_python(plan: Plan, original, nm, lines: list[str], indent: str) -> None:
    """The NumPy backend's code of a linear block solved by ``plan`` (see ``python._emit_block``)."""
    from .python import emit_tangents

    b = plan.block
    n = b.size
    tn = [nm.new(tv) for tv in b.tears]
    for a in b.inner:
        nm.new(a.symbol)
    body = [f"{indent}{nm.names[a.symbol]} = {nm.expr(a.expr)}" for a in b.inner]
    for t in tn:
        lines.append(f"{indent}{t} = 0.0")
    lines.extend(body)
    res = [f"_r{i}" for i in range(n)]
    lines.extend(f"{indent}_r{i} = {nm.expr(r)}" for i, r in enumerate(b.residuals))
    rows = emit_tangents(b, nm.expr, lambda lhs, rhs: lines.append(f"{indent}{lhs} = {rhs}"))
    ii = indent + "    "
    lines.append(f"{indent}try:")
    nb = [0]

    def solve_block(dm, cm):
        nb[0] += 1
        name = f"_X{nb[0]}"
        lines.append(f"{ii}{name} = _block_solve([{', '.join('[' + ', '.join(r) + ']' for r in dm)}], "
                     f"[{', '.join('[' + ', '.join(r) + ']' for r in cm)}])")
        return [[f"{name}[{r}][{c}]" for c in range(len(cm[0]))] for r in range(len(cm))], None

    xs, checks, orig = emit_solve(plan, rows, res, lambda lhs, rhs: lines.append(f"{ii}{lhs} = {rhs}"),
                                  solve_block=solve_block)
    lines.append(f"{ii}_ok = True")
    lines.extend(ii + s for s in _check_lines(checks, "py", "_ok"))
    lines.append(f"{indent}except ZeroDivisionError:")
    lines.append(f"{ii}_ok = False")
    lines.append(f"{indent}if _ok:")
    lines.extend(f"{ii}{t} = -{x}" for t, x in zip(tn, xs))
    lines.append(f"{indent}else:  # a zero or tiny pivot of the static order: dense LU with pivoting")
    lines.append(f"{ii}_J = np.zeros(({n}, {n}))")
    lines.extend(f"{ii}_J[{i}, {k}] = {c}" for (i, k), c in sorted(orig.items()))
    lines.append(f"{ii}try:")
    lines.append(f"{ii}    _d = np.linalg.solve(_J, np.array([{', '.join(res)}]))")
    lines.append(f"{ii}except np.linalg.LinAlgError:")
    lines.append(f"{ii}    raise _Singular({original.origins[:4]!r})")
    lines.extend(f"{ii}{t} = -_d[{k}]" for k, t in enumerate(tn))
    lines.extend(body)


def _signed(text: str) -> tuple[int, str]:
    """A printed number or name as (sign, magnitude text): ``"-2.0"`` -> (-1, ``"2.0"``)."""
    if text.startswith("-") and _NUMBER.fullmatch(text[1:]):
        return -1, text[1:]
    return 1, text


def _product(a: tuple, b: tuple) -> tuple[int, str]:
    """(sign, text) of the product of two signed factors, without multiplications by 1.0."""
    sign = a[0] * b[0]
    if not SHRINK:
        return 1, f"{_value(a)}*{_value(b)}"
    if a[1] == "1.0":
        return sign, b[1]
    if b[1] == "1.0":
        return sign, a[1]
    return sign, f"{a[1]}*{b[1]}"


def _sum(terms: list) -> str:
    """C text of the sum of signed terms, in order (``a + -b`` is written ``a - b``: the same IEEE result)."""
    out = ""
    for sign, t in terms:
        if not out:
            out = t if sign > 0 else f"-{t}"
        else:
            out += f" + {t}" if sign > 0 else f" - {t}"
    return out or "0.0"


def _value(term: tuple) -> str:
    return term[1] if term[0] > 0 else f"-{term[1]}"


def tangent_code(b, expr, emit, prefix: str, mark=None) -> list[list[tuple[int, str]]]:
    """Forward-mode tangents of ``b`` (as :func:`bondgraph.codegen.python.emit_tangents`), smaller.

    The same sums of the same products in the same order, so the same
    numbers, but: no multiplication by a partial of +-1 (a copy or a sign
    change), and a tangent that is one signed copy of another (or of a
    partial, or a constant) is that value itself, with no local of its own.
    Locals: ``<prefix>pd<n>`` (partials), ``<prefix>g<i>_<k>`` (tangents).
    ``mark(i)``, when given, is called before the code of inner variable i
    (and ``mark(-1 - r)`` before that of residual r).  Returns, per residual, the (column, C text) entries of the Newton matrix.
    """
    index = {tv: k for k, tv in enumerate(b.tears)}
    tangent: dict = {}  # (inner variable, tear k) -> (sign, text)
    counter = [0]

    def partial_names(parts):
        out = []
        for a, d in parts:
            text = expr(d) if SHRINK else None
            if d.is_Number:
                out.append((a, _signed(expr(d))))
            elif text is not None and (_NAME.fullmatch(text) or text[:1] == "-" and _NAME.fullmatch(text[1:])):
                out.append((a, (-1, text[1:]) if text[:1] == "-" else (1, text)))  # no copy
            else:
                counter[0] += 1
                pn = f"{prefix}pd{counter[0]}"
                emit(pn, expr(d))
                out.append((a, (1, pn)))
        return out

    def terms(pn, k):
        out = []
        for a, d in pn:
            j = index.get(a)
            if j is not None:
                if j == k:
                    out.append(d)
            elif (b.masks.get(a, 0) >> k) & 1:
                out.append(_product(d, tangent[(a, k)]))
        return out

    for i, (a, parts) in enumerate(zip(b.inner, b.partials)):
        if mark is not None:
            mark(i)
        pn = partial_names(parts)
        for k in _bits(b.masks[a.symbol]):
            ts = terms(pn, k)
            if not SHRINK:
                lhs = f"{prefix}g{i}_{k}"
                emit(lhs, _sum(ts))
                tangent[(a.symbol, k)] = (1, lhs)
            elif len(ts) == 1 and (_NAME.fullmatch(ts[0][1]) or _NUMBER.fullmatch(ts[0][1])):
                tangent[(a.symbol, k)] = ts[0]
            elif len(ts) == 1:
                lhs = f"{prefix}g{i}_{k}"
                emit(lhs, ts[0][1])
                tangent[(a.symbol, k)] = (ts[0][0], lhs)
            else:
                lhs = f"{prefix}g{i}_{k}"
                emit(lhs, _sum(ts))
                tangent[(a.symbol, k)] = (1, lhs)
    rows = []
    for r, (parts, mask) in enumerate(zip(b.res_partials, b.res_masks)):
        if mark is not None:
            mark(-1 - r)
        pn = partial_names(parts)
        row = []
        for k in _bits(mask):
            ts = terms(pn, k)
            if ts:
                row.append((k, _sum(ts)))
        rows.append(row)
    return rows


def _reads(b) -> set:
    """Symbols the expressions of block ``b`` read (inner assignments and residuals)."""
    out: set = set()
    for a in b.inner:
        out |= a.expr.free_symbols
    for r in b.residuals:
        out |= r.free_symbols
    return out


def work_need(plan: Plan) -> int:
    """Doubles of ``work`` (from its first free offset) that :func:`emit_c` uses for ``plan``."""
    n = plan.block.size
    entries = sum(bin(m).count("1") for m in plan.block.res_masks)
    return entries + n + (n * n if n <= MAX_FALLBACK else 0) + _scratch(plan)


def _scratch(plan: Plan) -> int:
    """Doubles of ``work`` for the diagonal blocks and right-hand columns of the block steps."""
    return sum(len(s[1]) * (len(s[1]) + len(s[4]) + 1) for s in plan.steps if _is_block_step(s))


_DEFINES = re.compile(r"\s*const double (\w+) = ")
_STORES = re.compile(r"\s*(work\[\d+\]) = ")
_SLOT = re.compile(r"work\[\d+\]")
_BLOCK_LOCAL = re.compile(r"\b(?:v\d+|b\d+_[a-z]+\d+(?:_\d+)?)\b")
#: the order in which :func:`_schedule` pulls the parts of a block (each after what it reads)
_PULL = ("elimination", "fallback", "tears", "inner, again", "inner, tears = 0", "residuals", "tangents")


def _schedule(lines: list[str], sections: list, units: dict) -> list[str]:
    """The statements of one structured block, each just before its first reader (depth first).

    Statements are pulled part by part in :data:`_PULL` order, each after
    the statements it reads, so that a value is computed close to where it is
    used: in a chunked function, fewer values cross a chunk boundary through
    ``work``.  Only the order of independent statements changes, so no number.
    The fallback item (no name of its own) reads every value stored in
    ``work``; the tears read after it.  Lines with the same key in ``units``
    (the tangents of one inner variable) are pulled together, in their order.
    """
    name = []
    index: dict = {}
    for i, line in enumerate(lines):
        m = _DEFINES.match(line) or _STORES.match(line)
        name.append(m.group(1) if m else None)
        if m:
            index[m.group(1)] = i
    stores = [i for i, line in enumerate(lines) if name[i] and "work[" in line.split(" = ", 2)[-2]]
    fallback = [i for i in range(len(lines)) if name[i] is None]
    deps = []
    for i, line in enumerate(lines):
        rhs = line.split(" = ", 1)[1] if name[i] else line
        d = [index[v] for v in _BLOCK_LOCAL.findall(rhs) if v in index and index[v] != i]
        if name[i] is not None and ": -work[" not in rhs:
            d += [index[v] for v in _SLOT.findall(rhs) if v in index and index[v] != i]
        if name[i] is None:
            d += stores
        elif ": -work[" in rhs:
            d += fallback
        deps.append(d)
    # units: the nodes of the walk
    unit_of = [units.get(i, ("line", i)) for i in range(len(lines))]
    members: dict = {}
    for i, u in enumerate(unit_of):
        members.setdefault(u, []).append(i)
    keys = list(members)
    uid = {u: j for j, u in enumerate(keys)}
    udeps = []
    for u in keys:
        mine = members[u]
        seen = set()
        d = []
        for i in mine:
            for x in deps[i]:
                j = uid[unit_of[x]]
                if j != uid[u] and j not in seen:
                    seen.add(j)
                    d.append(j)
        udeps.append(d)
    deps = udeps
    done = [False] * len(keys)
    out = []
    by_part = {part: (a, e) for part, a, e in sections}
    roots = []
    for part in _PULL:
        a, e = by_part.get(part, (0, 0))
        roots += (uid[unit_of[i]] for i in range(a, e))
    for root in roots + list(range(len(keys))):
        if done[root]:
            continue
        done[root] = True
        stack = [(root, iter(deps[root]))]
        while stack:
            node, it = stack[-1]
            for d in it:
                if not done[d]:
                    done[d] = True
                    stack.append((d, iter(deps[d])))
                    break
            else:
                stack.pop()
                out.extend(lines[i] for i in members[keys[node]])
    return out


def emit_c(em, plan: Plan, original, ind: str, singular: int, nan: int, live=None) -> None:
    """The C backend's code of a linear block solved by ``plan``, as single statements.

    Every statement is a ``const double`` at function scope named
    ``b<block>_<kind><n>`` (or a program local ``v<n>``) and assigned once,
    so that a chunked function may be cut anywhere (``c._split_items``):

    1. the inner variables at tears = 0 (those the residuals, the partials or
       the second pass read);
    2. the residuals, each also stored in ``work`` (R);
    3. the tangents (:func:`tangent_code`) and the Newton matrix entries, each
       also stored in ``work`` (E);
    4. the static sparse LU (:func:`emit_solve`); its multipliers' checks are
       folded into flags ``b<block>_ok<n>``;
    5. one item: when a check failed, the dense LU with partial pivoting of
       the matrix rebuilt from E and two static position tables
       (``bg_scatter_lu_solve``), its solution left in R;
    6. the tears (``-x``, or ``-R`` after the fallback);
    7. the inner variables again, with the tears, only those that depend on
       a tear and that ``live`` (the symbols read after this block, None: all)
       or another of them needs; the others keep their first value.
    """
    from .c import _AGAIN, _TEAR_MARK

    nm, L = em.nm, []
    b = plan.block
    n = b.size
    bid = em.block_id[id(original)]
    P = f"b{bid}_"
    stats = em.block_stats.setdefault("structured", {})

    sections: list = []  # (part, first line, end)

    def tally(part: str, start: int) -> None:
        stats[part] = stats.get(part, 0) + sum(x.count("\n") + 1 for x in L[start:])
        sections.append((part, start, len(L)))

    def define(lhs: str, rhs: str) -> None:
        L.append(f"{ind}const double {lhs} = {rhs};")

    base = em.base
    n_entries = sum(bin(m).count("1") for m in b.res_masks)
    eo, ro, jo = base, base + n_entries, base + n_entries + n
    em.work = max(em.work, base + work_need(plan))
    em.lines.append(f"{ind}/* block {bid}: linear, {original.size} tear(s), solved with {n} local tears in "
                    f"{plan.groups} groups by a static sparse LU */")
    # which inner variables each pass needs
    inner_syms = [a.symbol for a in b.inner]
    pos = {s: i for i, s in enumerate(inner_syms)}
    tear_set = set(b.tears)
    depends = [b.masks[s] != 0 for s in inner_syms]
    later = set(inner_syms) | tear_set if live is None or not SHRINK else live
    need2 = [False] * len(inner_syms)
    tear_needed = [tv in later for tv in b.tears]
    for i in reversed(range(len(inner_syms))):
        if inner_syms[i] in later:
            need2[i] = True
        if need2[i] and depends[i]:
            for s in b.inner[i].expr.free_symbols:
                j = pos.get(s)
                if j is not None:
                    need2[j] = True
                elif s in tear_set:
                    tear_needed[b.tears.index(s)] = True
    need1 = [need2[i] and not depends[i] for i in range(len(inner_syms))]
    if not SHRINK:
        need1 = [True] * len(inner_syms)
        depends = [True] * len(inner_syms)
    seeds: set = set()
    for r in b.residuals:
        seeds |= r.free_symbols
    for parts in list(b.partials) + list(b.res_partials):
        for _a, d in parts:
            if not d.is_Number:
                seeds |= d.free_symbols
    for i in reversed(range(len(inner_syms))):
        if inner_syms[i] in seeds:
            need1[i] = True
        if need1[i]:
            for s in b.inner[i].expr.free_symbols:
                j = pos.get(s)
                if j is not None:
                    need1[j] = True
    # 1. the inner variables at tears = 0: each printed once with the tears as marks
    for k, tv in enumerate(b.tears):
        nm.names[tv] = f"@T{k}@"
    first = [nm.fresh(s) for s in inner_syms]
    texts = [nm.expr(a.expr) if (need1[i] or need2[i]) else None for i, a in enumerate(b.inner)]
    start = len(L)
    # at tears = 0 the tears' terms vanish exactly: substituted before printing (ZERO_FOLD), so
    # that no product by 0.0 is printed (gcc keeps 0.0*x: it is not 0 for an infinite x), and an
    # inner variable that is then a number is that number in its readers
    zero: dict = {tv: sp.Integer(0) for tv in b.tears} if ZERO_FOLD else {}
    for i, (lhs, text) in enumerate(zip(first, texts)):
        if need1[i]:
            if ZERO_FOLD and depends[i]:
                e0 = b.inner[i].expr.xreplace(zero)
                if e0.is_Number:
                    zero[inner_syms[i]] = e0
                define(lhs, nm.expr(e0))
            else:
                define(lhs, _TEAR_MARK.sub("0.0", text))
    tally("inner, tears = 0", start)
    for tv in b.tears:
        nm.names[tv] = "0.0"
    # 2. residuals
    start = len(L)
    res = [f"{P}r{i}" for i in range(n)]
    for i, r in enumerate(b.residuals):
        L.append(f"{ind}const double {P}r{i} = work[{ro + i}] = {nm.expr(r.xreplace(zero) if zero else r)};")
    tally("residuals", start)
    # 3. tangents and matrix entries
    start = len(L)
    bundle: dict = {}  # line -> its inner variable: the tangents of one variable stay together
    cur_unit = [None]

    def tdefine(lhs: str, rhs: str) -> None:
        bundle[len(L)] = cur_unit[0]
        define(lhs, rhs)

    rows = tangent_code(b, nm.expr, tdefine, P, lambda i: cur_unit.__setitem__(0, i))
    tally("tangents", start)
    start = len(L)
    stored: list = []  # (position in the dense matrix, value name) in E order

    def entry(lhs: str, rhs: str) -> str:
        slot = f"work[{eo + len(stored)}]"
        L.append(f"{ind}{slot} = {rhs};")
        stored.append(slot)
        return slot

    so = [jo + (n * n if n <= MAX_FALLBACK else 0)]

    def solve_block(dm, cm):
        # D and C stored in work, D^-1 C in place of C by bg_block_solve (partial pivoting);
        # the comments name what the call reads and, in its readers, the call (for _schedule)
        m, nc = len(dm), len(cm[0])
        o, oc = so[0], so[0] + m * m
        so[0] += m * (m + nc)
        for r in range(m):
            for c in range(m):
                L.append(f"{ind}work[{o + r * m + c}] = {dm[r][c]};")
        for r in range(m):
            for c in range(nc):
                L.append(f"{ind}work[{oc + r * nc + c}] = {cm[r][c]};")
        name = f"{P}bs{len(L)}"
        slots = " ".join(f"work[{x}]" for x in range(o, oc + m * nc))
        define(name, f"bg_block_solve({m}, {nc}, work + {o}, work + {oc}) /* {slots} */")
        return [[f"work[{oc + r * nc + c}] /* {name} */" for c in range(nc)] for r in range(m)], name

    xs, checks, orig = emit_solve(plan, rows, res, define, P, entry, solve_block)
    # the entries in the order of the elimination's pivot rows (group by group)
    rank = {p: r for r, p in enumerate(p for st in plan.steps for p in step_rows(st))}
    row_of = {c: i for (i, _k), c in orig.items()}
    L[start:start + len(stored)] = sorted(L[start:start + len(stored)],
                                          key=lambda x: rank[row_of[x.split(" = ", 1)[0].strip()]])
    where = {c: i * n + k for (i, k), c in orig.items() if c != "1.0"}
    units = sorted(i * n + k for (i, k), c in orig.items() if c == "1.0")
    # 4. fold the checks into flags, each right after its last multiplier
    lim = repr(MAX_MULTIPLIER)
    flag = None
    at = {m.group(1): i for i, m in ((i, _DEFINES.match(x)) for i, x in enumerate(L)) if i >= start and m}
    flags = []
    for j in range(0, len(checks), 16):
        part = " && ".join(f"fabs({c}) <= {lim}" for c in checks[j:j + 16])
        new = f"{P}ok{j // 16}"
        flags.append((max(at[c] for c in checks[j:j + 16]) + 1,
                      f"{ind}const double {new} = {f'{flag} != 0.0 && {part}' if flag else part};"))
        flag = new
    for i, line in reversed(flags):
        L.insert(i, line)
    tally("elimination", start)
    # 5. the dense fallback
    start = len(L)
    if flag is not None:
        if n <= MAX_FALLBACK:
            pos_e = ", ".join(str(where[c]) for c in stored)
            tab = [f"static const int E_[{len(stored)}] = {{{pos_e}}};" if stored else "",
                   f"static const int U_[{len(units)}] = {{{', '.join(map(str, units))}}};" if units else ""]
            L.append(f"{ind}if ({flag} == 0.0) {{ /* a zero or tiny pivot of the static order: dense LU "
                     f"with pivoting */ {' '.join(t for t in tab if t)} int piv_[{n}]; "
                     f"int rc_ = bg_scatter_lu_solve({n}, {len(stored)}, {'E_' if stored else '0'}, "
                     f"work + {eo}, {len(units)}, {'U_' if units else '0'}, work + {jo}, work + {ro}, piv_); "
                     f"if (rc_) BG__FAIL({bid}, rc_ == 2 ? {nan} : {singular}); }}")
        else:
            L.append(f"{ind}if ({flag} == 0.0) BG__FAIL({bid}, {singular});")
    tally("fallback", start)
    # 6. tears
    start = len(L)
    tears = []
    for k, tv in enumerate(b.tears):
        if not tear_needed[k]:
            tears.append(None)
            nm.names[tv] = f"@unused {tv}@"
            continue
        tears.append(nm.fresh(tv))
        if flag is not None and n <= MAX_FALLBACK:
            define(tears[-1], f"{flag} != 0.0 ? -{xs[k]} : -work[{ro + k}]")
        else:
            define(tears[-1], f"-{xs[k]}")
    tally("tears", start)
    # 7. the inner variables again, with the tears
    start = len(L)
    second: dict = {}
    for i, s in enumerate(inner_syms):
        if need2[i] and depends[i]:
            second[first[i]] = nm.fresh(s)
        elif not need2[i]:
            nm.names[s] = f"@unused {s}@"  # a compile error if ever read

    def again(m):
        return tears[int(m.group(1))] if m.group(1) is not None else second.get(m.group(0), m.group(0))

    for i, (old, text) in enumerate(zip(first, texts)):
        if old in second:
            define(second[old], _AGAIN.sub(again, text))
    tally("inner, again", start)
    em.lines.extend(_schedule(L, sections, bundle))


# ------------------------------------------------------------------ block pivoting
#: "block": each group's pivots that are not safe by construction are eliminated together as one
#: small dense block with run-time partial pivoting (:func:`block_elimination`); "static": the
#: scalar static order of :func:`elimination` (with :func:`_safe_order`), as before.  The default
#: stays "static": block pivoting measured slower (chain N = 64: 181 us per call against 86,
#: mobile_manipulator_hands 157 against 110) and still refuses the 56-DOF robot (a diagonal
#: block ill-conditioned at rest), see docs/benchmarks.md "Block pivoting (issue 9)"
PIVOTING = os.environ.get("BONDGRAPH_BLOCK_PIVOTING", "static")
#: a diagonal block whose largest pivot is below this of its largest entry sends the whole block
#: to the dense fallback (as bg_lu_solve)
BLOCK_PIVOT = 1e-14
#: a block plan whose diagonal block has, at the initial point, a ratio of largest entry to
#: smallest pivot above this is refused (the block keeps the dense solve)
SAFE_RATIO = 1e8
#: an unmodified constant entry is a static pivot when its magnitude is within these bounds
STATIC_PIVOT = (0.5, 2.0)
#: the static substitutions before the group stages may couple two groups that were within this
#: many coupling steps of a common group (1: siblings, a grandparent); no further
FILL_REACH = 1


def _is_block_step(step) -> bool:
    return len(step) == 5


def step_rows(step) -> list:
    """The pivot rows of one elimination step (scalar ``(p, k, below, right)`` or block
    ``("block", rows, cols, below, right)``)."""
    return list(step[1]) if _is_block_step(step) else [step[0]]


def block_elimination(res_masks: list[int], group: list, constant: list,
                      at_point: list | None = None) -> tuple[list, int] | None:
    """Elimination by group, leaves to root: (steps, flops), or None (no forest, no matching).

    Per group, first the columns whose pivot (their matched row) is an unmodified constant
    entry of magnitude within :data:`STATIC_PIVOT` (a substitution by an equation of
    coefficient +-1, as the tearing itself does), one by one in Markowitz order: scalar steps
    ``(p, k, below, right)``.  Then the group's other columns and their matched rows as one
    dense diagonal block, factored at run time with partial pivoting over its rows: a step
    ``("block", rows, cols, below, right)``; the Schur complement goes onto ``below`` x
    ``right``.  ``constant[i]`` maps the columns of row i to their value where the entry is a
    number (None otherwise).  ``at_point`` (:func:`_point_rows`: the values at the initial
    point, None where unknown) is replayed alongside: a diagonal block singular there keeps
    only a nonsingular part (greedy, by rank), and the rest of its rows and columns go on to
    the next group's block.
    """
    n = len(res_masks)
    rows = {i: set(_bits(m)) for i, m in enumerate(res_masks)}
    if all(i in rows[i] for i in range(n)):
        row_of = list(range(n))
    else:
        bg = nx.Graph()
        left = list(range(n))
        bg.add_nodes_from(left)
        bg.add_nodes_from(range(n, 2 * n))
        for i, cs in rows.items():
            bg.add_edges_from((i, n + k) for k in cs)
        match = nx.bipartite.maximum_matching(bg, top_nodes=left)
        if sum(1 for k in range(n) if n + k in match) < n:
            return None
        row_of = [match[n + k] for k in range(n)]
    cols: dict = {k: set() for k in range(n)}
    for i, cs in rows.items():
        for k in cs:
            cols[k].add(i)
    # the entries' values where they are known when the code is generated (constants, and
    # what scalar steps on constant pivots make of them); absent: structural zero; None: unknown
    value: dict = {(i, k): v for i, r in enumerate(constant) for k, v in r.items()}
    pv: dict = {(i, k): v for i, r in enumerate(at_point) for k, v in r.items()} if at_point else None
    lo, hi = STATIC_PIVOT

    def static_ok(k):
        v = value.get((row_of[k], k), 0.0)
        return v is not None and lo <= abs(v) <= hi

    steps, flops = [], 0
    coupled = {(group[i], group[k]) for i, cs in rows.items() for k in cs}
    for _ in range(FILL_REACH):
        nbr: dict = {}
        for a, c in coupled:
            nbr.setdefault(a, set()).add(c)
            nbr.setdefault(c, set()).add(a)
        coupled = coupled | {(a, c) for x in nbr for a in nbr[x] for c in nbr[x]}

    def scalar_step(k):
        nonlocal flops
        p = row_of[k]
        below = sorted(cols[k] - {p})
        right = sorted(rows[p] - {k})
        vp = value[(p, k)]
        for i in below:
            ri = rows[i]
            ri.discard(k)
            a = value.get((i, k), 0.0)
            mult = None if a is None else a / vp
            for j in right:
                u, w = value.get((p, j), 0.0), value.get((i, j), 0.0)
                value[(i, j)] = None if mult is None or u is None or w is None else w - mult * u
                if pv is not None:
                    pa, pp = pv.get((i, k), 0.0), pv.get((p, k), 0.0)
                    pu, pw = pv.get((p, j), 0.0), pv.get((i, j), 0.0)
                    pv[(i, j)] = None if None in (pa, pp, pu, pw) or pp == 0.0 else pw - pa / pp * pu
                if j not in ri:
                    ri.add(j)
                    cols[j].add(i)
        for j in right:
            cols[j].discard(p)
        del rows[p]
        del cols[k]
        steps.append((p, k, below, right))
        flops += len(below) * (2 * len(right) + 3) + 2 * len(right) + 1

    # 1. the static substitutions of every group first (before the neighbours' Schur
    # complements modify their pivots), where they couple no two groups that were not coupled
    left = set(range(n))
    while True:
        cand = sorted((((len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c) for c in left if static_ok(c)))
        done = False
        for _mk, k in cand:
            p = row_of[k]
            if all((group[i], group[j]) in coupled for i in cols[k] if i != p for j in rows[p] if j != k):
                left.discard(k)
                scalar_step(k)
                done = True
                break
        if not done:
            break
    # 2. group by group, leaves to root over what is left
    masks = [0] * n
    for i, cs in rows.items():
        for k in cs:
            masks[i] |= 1 << k
    rest = sorted(left)
    sub_group = [group[k] for k in rest]
    pos = {k: x for x, k in enumerate(rest)}
    sub_masks = [0] * len(rest)
    for k in rest:
        for j in rows[row_of[k]]:
            sub_masks[pos[k]] |= 1 << pos[j]
    order = group_order(sub_masks, sub_group) if rest else []
    if order is None:
        order = _min_degree_groups(sub_masks, sub_group)
    rank = {g: r for r, g in enumerate(order)}
    stages = [set() for _ in order]
    for k in rest:
        stages[rank[group[k]]].add(k)
    carried: list = [set() for _ in stages]  # rows handed on to each stage
    rows_of_group: dict = {}
    for k in rest:
        rows_of_group.setdefault(group[row_of[k]], []).append(row_of[k])
    for si, stage in enumerate(stages):
        carry_rows = carried[si]
        while True:
            cand = [k for k in stage if row_of[k] in rows and static_ok(k)]
            if not cand:
                break
            k = min(cand, key=lambda c: ((len(cols[c]) - 1) * (len(rows[row_of[c]]) - 1), c))
            stage.discard(k)
            scalar_step(k)
        pool = sorted({i for i in rows_of_group.get(order[si], ()) if i in rows} | {i for i in carry_rows if i in rows})
        if not stage and not pool:
            continue
        # the diagonal block: a matching of the pool's rows to the stage's columns over the
        # entries not known to be zero; what it leaves goes on to the next stage
        bg = nx.Graph()
        bg.add_nodes_from(("r", i) for i in pool)
        bg.add_nodes_from(("c", k) for k in stage)
        for i in pool:
            bg.add_edges_from((("r", i), ("c", k)) for k in rows[i] if k in stage and value.get((i, k)) != 0.0)
        match = nx.bipartite.maximum_matching(bg, top_nodes=[("r", i) for i in pool])
        ks = sorted(k for k in stage if ("c", k) in match)
        ps = [match[("c", k)][1] for k in ks]
        if pv is not None and ks:
            ks, ps = _regular_part(pv, ks, sorted(set(pool)))
        pset, kset = set(ps), set(ks)
        carry_rows = set(pool) - pset
        leftover = stage - kset
        if leftover or carry_rows:
            if si + 1 == len(stages):
                return None  # singular where it is known
            # each to the first later group whose rows (for a column) or columns (for a row)
            # it couples with, else to the next
            for k in leftover:
                later = [rank[group[i]] for i in cols[k] if i not in pset and rank[group[i]] > si]
                stages[min(later, default=si + 1)].add(k)
            for i in carry_rows:
                later = [rank[group[j]] for j in rows[i] if j not in kset and rank[group[j]] > si]
                carried[min(later, default=si + 1)].add(i)
        if not ks:
            stage.clear()
            continue
        below = sorted(set().union(*(cols[k] for k in ks)) - pset)
        right = sorted(set().union(*(rows[p] for p in ps)) - kset)
        if pv is not None and not _replay_block(pv, ps, ks, below, right):
            return None  # ill-conditioned at the initial point: the block keeps the dense solve
        for i in below:
            ri = rows[i]
            ri -= kset
            for j in right:
                value[(i, j)] = None
                if j not in ri:
                    ri.add(j)
                    cols[j].add(i)
        for j in right:
            cols[j] -= pset
        for p in ps:
            del rows[p]
        for k in ks:
            del cols[k]
        stage.clear()
        m, nc = len(ks), len(right) + 1
        # LU with pivot search and swaps (twice a flop), the solve of nc columns, the update
        # of the rows below (dense over the block's columns) and the back substitution
        flops += 2 * (2 * m ** 3 // 3) + 2 * m * m * nc + 2 * len(below) * m * nc + 2 * m * len(right)
        steps.append(("block", ps, ks, below, right))
    return steps, flops


def _regular_part(pv: dict, ks: list, pool: list) -> tuple[list, list]:
    """Columns ``ks`` and rows of ``pool`` whose block is nonsingular at the point (greedy by
    rank, 1e-10 of the equilibrated block; all of ``ks`` where a value is unknown)."""
    import numpy as np

    a = np.array([[pv.get((i, k), 0.0) if pv.get((i, k), 0.0) is not None else np.nan for k in ks]
                  for i in pool])
    if not np.isfinite(a).all():
        # unknown values: the structural matching (rows as matched) is kept
        return ks, _matched_rows(pv, ks, pool)
    # equilibrated (rows, then columns, by their largest entry): a finger's articulated inertia
    # of 1e-7 next to a torso's of 1 is not a rank deficiency; an exact cancellation is
    for _ in range(2):
        r = np.abs(a).max(axis=1, keepdims=True)
        a = a / np.where(r > 0, r, 1.0)
        c = np.abs(a).max(axis=0, keepdims=True)
        a = a / np.where(c > 0, c, 1.0)
    tol = 1e-10
    cs, rs = [], []
    for c in range(len(ks)):
        trial = cs + [c]
        if np.linalg.matrix_rank(a[:, trial], tol=tol) == len(trial):
            cs = trial
    for r in range(len(pool)):
        trial = rs + [r]
        if len(rs) < len(cs) and np.linalg.matrix_rank(a[np.ix_(trial, cs)], tol=tol) == len(trial):
            rs = trial
    if len(rs) < len(cs):  # the columns again, independent on those rows
        sub = []
        for c in cs:
            trial = sub + [c]
            if len(sub) < len(rs) and np.linalg.matrix_rank(a[np.ix_(rs, trial)], tol=tol) == len(trial):
                sub = trial
        cs = sub
    return [ks[c] for c in cs], [pool[r] for r in rs]


def _matched_rows(pv: dict, ks: list, pool: list) -> list:
    bg = nx.Graph()
    bg.add_nodes_from(("r", i) for i in pool)
    for i in pool:
        bg.add_edges_from((("r", i), ("c", k)) for k in ks if (i, k) in pv)
    match = nx.bipartite.maximum_matching(bg, top_nodes=[("r", i) for i in pool])
    return [match[("c", k)][1] for k in ks]


def _replay_block(pv: dict, ps: list, ks: list, below: list, right: list) -> bool:
    """The point values of ``below`` x ``right`` after the block step (None where unknown);
    False when the block's pivot ratio there (as ``bg_block_solve`` returns it) exceeds
    :data:`SAFE_RATIO`."""
    import numpy as np

    def get(i, k):
        v = pv.get((i, k), 0.0)
        return np.nan if v is None else v

    d = np.array([[get(p, k) for k in ks] for p in ps])
    if np.isfinite(d).all():
        try:
            block_solve(d.tolist(), [[1.0]] * len(ks))
            a = d.copy()
            least, scale = np.inf, np.abs(a).max()
            for k in range(len(ks)):
                p = k + int(np.argmax(np.abs(a[k:, k])))
                a[[k, p]] = a[[p, k]]
                least = min(least, abs(a[k, k]))
                a[k + 1:, k:] -= np.outer(a[k + 1:, k] / a[k, k], a[k, k:])
            if scale / least > SAFE_RATIO:
                return False
        except ZeroDivisionError:
            return False
    c = np.array([[get(p, j) for j in right] for p in ps]).reshape(len(ps), len(right))
    l = np.array([[get(i, k) for k in ks] for i in below]).reshape(len(below), len(ks))
    try:
        upd = l @ np.linalg.solve(d, c) if right and below else np.zeros((len(below), len(right)))
    except np.linalg.LinAlgError:
        upd = np.full((len(below), len(right)), np.nan)
    for a, i in enumerate(below):
        for bj, j in enumerate(right):
            v = get(i, j) - upd[a, bj]
            pv[(i, j)] = float(v) if np.isfinite(v) else None
    return True


def _block_plan(b) -> Plan | None:
    """:func:`_plan` with :func:`block_elimination`: the cheapest granularity among
    :data:`CLUSTER_SIZES` by the block elimination's estimated cost (which reads the constant
    entries, so the partials), or None when it is not below :data:`GAIN` of the dense cost."""
    n = b.size
    dense = _tangent_cost(b) + 2 * (2 * n ** 3 // 3 + 2 * n * n)
    best, seen = None, []
    for size in CLUSTER_SIZES:
        shape, _ng = local_block(b, size, structure_only=True)
        if shape is None:
            continue
        sig = (tuple(shape.res_masks), tuple(shape.groups))
        if sig in seen:
            continue
        seen.append(sig)
        blk, ngroups = local_block(b, size)
        if blk is None:
            continue
        blk._point = getattr(b, "_point", None)
        el = block_elimination(blk.res_masks, blk.groups, _point_rows(blk, None),
                               _point_rows(blk) if blk._point is not None else None)
        if el is None:
            continue
        cost = _tangent_cost(blk) + el[1]
        if best is None or cost < best[0]:
            best = (cost, size, blk, ngroups, el[0])
    if best is None:
        return None
    cost, size, blk, ngroups, steps = best
    if MODE != "structured" and not cost < GAIN * dense:
        return None
    blk._point = getattr(b, "_point", None)
    plan = Plan(blk, steps, ngroups, cost, dense)
    plan.cluster = size
    return plan


def _min_degree_groups(res_masks: list[int], group: list) -> list:
    """The groups in minimum-degree order of their coupling graph (the elimination game: a
    group eliminated couples its neighbours; ties by name): leaves first on a tree with a few
    extra couplings (the fingers' joints that read their grandparent's variables)."""
    adj: dict = {g: set() for g in set(group)}
    for i, m in enumerate(res_masks):
        for k in _bits(m):
            if group[i] != group[k]:
                adj[group[i]].add(group[k])
                adj[group[k]].add(group[i])
    order = []
    heap = [(len(nb), str(g), g) for g, nb in adj.items()]
    heapq.heapify(heap)
    while heap:
        d, _s, g = heapq.heappop(heap)
        if g not in adj or d != len(adj[g]):
            continue
        nb = adj.pop(g)
        order.append(g)
        for h in nb:
            adj[h].discard(g)
            adj[h] |= nb - {h}
        for h in nb:
            heapq.heappush(heap, (len(adj[h]), str(h), h))
    return order


def block_solve(d: list, c: list) -> list:
    """``d^-1 c`` by LU with partial pivoting (the NumPy backend's diagonal blocks).

    Raises ZeroDivisionError when a pivot is at most :data:`BLOCK_PIVOT` of the block's
    largest entry, when that ratio exceeds :data:`MAX_MULTIPLIER`, or when an entry is not
    finite (the generated code then takes the dense fallback), as ``bg_block_solve`` in
    bg_linalg.h (which returns the ratio for the generated code to check).
    """
    import numpy as np

    a = np.array(d, dtype=float)
    x = np.array(c, dtype=float)
    m = len(a)
    scale = float(np.abs(a).max()) if m else 0.0
    if not np.isfinite(scale) or not np.isfinite(x).all() or scale == 0.0:
        raise ZeroDivisionError("block")
    for k in range(m):
        p = k + int(np.argmax(np.abs(a[k:, k])))
        if not abs(a[p, k]) > BLOCK_PIVOT * scale or not scale / abs(a[p, k]) <= MAX_MULTIPLIER:
            raise ZeroDivisionError("block")
        if p != k:
            a[[k, p]] = a[[p, k]]
            x[[k, p]] = x[[p, k]]
        if k + 1 < m:
            l = a[k + 1:, k] / a[k, k]
            a[k + 1:, k:] -= np.outer(l, a[k, k:])
            x[k + 1:] -= np.outer(l, x[k])
    for k in reversed(range(m)):
        x[k] = (x[k] - a[k, k + 1:] @ x[k + 1:]) / a[k, k]
    return x.tolist()

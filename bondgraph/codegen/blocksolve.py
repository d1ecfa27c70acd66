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
   without fill-in — the articulated-body recursion), printed as straight-line
   code over the nonzeros.  Each multiplier is checked at run time; when one
   is not finite or exceeds :data:`MAX_MULTIPLIER` (a zero or tiny pivot of the
   static order), the same matrix is solved by dense LU with partial pivoting
   instead, so no nonsingular block is refused.

The solution is the exact solution of the same affine equations (no element
is added), so only rounding differs from the dense solve.  The structured
form is used only when its estimated cost (tangent terms plus elimination
flops) is below :data:`GAIN` times that of the dense form; ``MODE`` (or the
environment variable ``BONDGRAPH_BLOCK_SOLVE``: ``auto``, ``dense``,
``structured``) overrides the choice.  It serves the derivative, output and
variable programs; the implicit form (``mass_matrix``) and the symbolic
Jacobian keep the default tears.
"""
from __future__ import annotations

import gc
import heapq
import os
from dataclasses import dataclass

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
#: the structured form is used when its estimated cost is below GAIN x the dense one
GAIN = 0.95
#: a multiplier above this (or not finite) sends the block to the dense fallback
MAX_MULTIPLIER = 1e12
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
    """Merge groups holding no seed variable into the neighbour they share most edges with."""
    parent: dict = {}

    def find(g):
        while parent.get(g, g) != g:
            g = parent[g]
        return g

    def has_seed(g):
        return g in seeded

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
            if has_seed(g) or find(g) != g:
                continue
            cands = [(n, h) for h, n in edges[g].items() if has_seed(find(h))]
            if not cands:
                continue
            _n, h = max(cands, key=lambda c: (c[0], c[1]))
            parent[g] = find(h)
            changed = True
            break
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


def group_order(res_masks: list[int], group: list) -> list | None:
    """The groups leaves to root when the groups' coupling graph is a forest (each tree
    rooted at its centre), else None."""
    g = nx.Graph()
    g.add_nodes_from(sorted(set(group), key=str))
    for i, m in enumerate(res_masks):
        for k in _bits(m):
            if group[i] != group[k]:
                g.add_edge(group[i], group[k])
    if not nx.is_forest(g):
        return None
    order = []
    for comp in sorted(nx.connected_components(g), key=lambda c: min(map(str, c))):
        tree = g.subgraph(comp)
        root = min(nx.center(tree), key=str)
        order.extend(nx.dfs_postorder_nodes(tree, root))
    return order


def _fill(k: int, p: int, rows: dict, cols: dict) -> int:
    """New nonzeros that pivoting on (p, k) would create."""
    right = rows[p]
    n = 0
    for i in cols[k]:
        if i != p:
            ri = rows[i]
            n += sum(1 for j in right if j != k and j not in ri)
    return n


def elimination(res_masks: list[int], group: list | None = None, least_fill: bool = True) -> tuple[list, int] | None:
    """Static sparse LU of a matrix with row patterns ``res_masks``: (steps, flops), or None.

    Pivots are the entries of a perfect matching of rows to columns (the
    diagonal when every row holds its own column); the order is Markowitz's
    (least fill first, then least (|column| - 1)(|row| - 1), then by index;
    Markowitz alone in stages above :data:`MIN_FILL_STAGE` columns), group by group
    when ``group`` (the group of each column) is given and the groups form a
    forest: leaves to root, so that the fill stays inside each parent.
    """
    n = len(res_masks)
    order = group_order(res_masks, group) if group is not None else None
    rows = {i: set(_bits(m)) for i, m in enumerate(res_masks)}
    if all(i in rows[i] for i in range(n)):
        row_of = list(range(n))
    else:
        bg = nx.Graph()
        left = [("r", i) for i in range(n)]
        bg.add_nodes_from(left)
        bg.add_nodes_from(("c", k) for k in range(n))
        for i, cs in rows.items():
            bg.add_edges_from((("r", i), ("c", k)) for k in cs)
        match = nx.bipartite.maximum_matching(bg, top_nodes=left)
        if sum(1 for k in range(n) if ("c", k) in match) < n:
            return None
        row_of = [match[("c", k)][1] for k in range(n)]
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
    steps, flops = [], 0
    for stage in stages:
        while stage:
            if least_fill and len(stage) <= MIN_FILL_STAGE:
                k = min(stage, key=lambda c: (_fill(c, row_of[c], rows, cols),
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
            remaining.discard(k)
            steps.append((p, k, below, right))
            flops += len(below) * (2 * len(right) + 3) + 2 * len(right) + 1
    return steps, flops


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


def _plan(b) -> Plan | None:
    best = None
    for size in CLUSTER_SIZES:  # the cheapest granularity, by the structure alone
        blk, ngroups = local_block(b, size, structure_only=True)
        if blk is None:
            continue
        el = elimination(blk.res_masks, blk.groups, least_fill=False)
        if el is None:
            continue
        cost = _tangent_cost(blk) + el[1]
        if best is None or cost < best[0]:
            best = (cost, size)
    if best is None:
        return None
    blk, ngroups = local_block(b, best[1])
    if blk is None:
        return None
    el = elimination(blk.res_masks, blk.groups)
    if el is None:
        return None
    steps, flops = el
    n = b.size
    # the dense LU is a loop with pivot search and row swaps: about twice the cost per flop
    dense = _tangent_cost(b) + 2 * (2 * n ** 3 // 3 + 2 * n * n)
    cost = _tangent_cost(blk) + flops
    if MODE != "structured" and not cost < GAIN * dense:
        return None
    plan = Plan(blk, steps, ngroups, cost, dense)
    plan.cluster = best[1]
    return plan


# ------------------------------------------------------------------ emission
def emit_solve(plan: Plan, rows: list, res: list[str], emit) -> tuple[list[str], list[str], dict]:
    """Straight-line sparse LU of the Newton matrix of ``plan.block``.

    ``rows[i]`` are the (column, expression) entries of row i (from
    ``emit_tangents``), ``res[i]`` the residual values at zero tears;
    ``emit(lhs, rhs)`` writes one assignment to a new local.  Returns the
    names of the solution ``x`` (``J x = r``; the tears are ``-x``) by column
    , the names of the multipliers to check (finite, at most
    :data:`MAX_MULTIPLIER` in magnitude) and the matrix entries
    ``{(row, col): name}`` (for the dense fallback).
    """
    cur: dict = {}
    count = [0]

    def new(prefix: str) -> str:
        count[0] += 1
        return f"_{prefix}{count[0]}"

    one = {"1", "1.0", "(1)", "(1.0)"}
    for i, row in enumerate(rows):
        for k, c in row:
            if c.strip() in one:
                cur[(i, k)] = "1.0"
            else:
                nm = new("a")
                emit(nm, c)
                cur[(i, k)] = nm
    orig = dict(cur)
    b = {i: res[i] for i in range(len(rows))}
    inv: dict = {}
    checks: list[str] = []
    for p, k, below, right in plan.steps:
        piv = cur.get((p, k))
        if piv is None:
            piv = "0.0"
        if piv == "1.0":
            inv[k] = None
        else:
            nm = new("ip")
            emit(nm, f"1.0/{piv}")
            inv[k] = nm
            if not below:
                checks.append(nm)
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
    x: dict = {}
    for p, k, below, right in reversed(plan.steps):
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
    xs, checks, orig = emit_solve(plan, rows, res, lambda lhs, rhs: lines.append(f"{ii}{lhs} = {rhs}"))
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


def emit_c(em, plan: Plan, original, ind: str, singular: int, nan: int) -> None:
    """The C backend's code of a linear block solved by ``plan`` (see ``c._Emitter.block``)."""
    from .python import emit_tangents

    nm, L = em.nm, em.lines
    b = plan.block
    n = b.size
    bid = em.block_id[id(original)]
    L.append(f"{ind}/* block {bid}: linear, {original.size} tear(s), solved with {n} local tears in "
             f"{plan.groups} groups by a static sparse LU */")
    tn = [nm.new(tv) for tv in b.tears]
    em.declare(tn, ind, zero=True)
    em.declare([nm.new(a.symbol) for a in b.inner], ind)
    L.append(f"{ind}{{")
    ii = ind + "    "
    body = [f"{ii}{nm.names[a.symbol]} = {nm.expr(a.expr)};" for a in b.inner]
    L.extend(body)
    res = [f"r{i}_" for i in range(n)]
    L.extend(f"{ii}const double r{i}_ = {nm.expr(r)};" for i, r in enumerate(b.residuals))

    def emit(lhs, rhs):
        L.append(f"{ii}const double {lhs} = {rhs};")

    rows = emit_tangents(b, nm.expr, emit)
    xs, checks, orig = emit_solve(plan, rows, res, emit)
    L.append(f"{ii}int ok_ = 1;")
    L.extend(ii + s for s in _check_lines(checks, "c", "ok_"))
    L.append(f"{ii}if (ok_) {{")
    L.extend(f"{ii}    {t} = -{x};" for t, x in zip(tn, xs))
    L.append(f"{ii}}} else {{ /* a zero or tiny pivot of the static order: dense LU with pivoting */")
    i3 = ii + "    "
    if n <= MAX_FALLBACK:
        L.extend(em.matrices(n, 1, i3))
        L.append(f"{i3}for (int i_ = 0; i_ < {n * n}; ++i_) J0_[i_] = 0.0;")
        L.extend(f"{i3}J0_[{i * n + k}] = {c};" for (i, k), c in sorted(orig.items()))
        L.extend(f"{i3}r_[{i}] = {r};" for i, r in enumerate(res))
        L.append(f"{i3}{{ int rc_ = bg_lu_solve({n}, J0_, r_, piv_); "
                 f"if (rc_) BG__FAIL({bid}, rc_ == 2 ? {nan} : {singular}); }}")
        L.extend(f"{i3}{t} = -r_[{k}];" for k, t in enumerate(tn))
    else:
        L.append(f"{i3}BG__FAIL({bid}, {singular});")
    L.append(f"{ii}}}")
    L.extend(body)
    L.append(f"{ind}}}")

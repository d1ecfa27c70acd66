"""Repeated code as loops over instances (issue 9, "emit less code"); on for big functions.

Stage: rewrites the function-scope items of one C function of the C backend
(:func:`bondgraph.codegen.c._function`, before chunking) and returns the new
items.  Used when :func:`enabled` for that function: ``$BONDGRAPH_C_TEMPLATE=1``
(always) / ``0`` (never), else :data:`ENABLED` when set, else by size: functions
of at least :data:`MIN_PROGRAM` items.

A model built of identical components gives a program in which runs of
consecutive statements repeat up to the names of their values and their
float literals: the forward kinematics of every link of a chain, the same
elimination step of every group of the structured solve, ...  Here such a
*tandem repeat* (k >= 2 consecutive copies of a p-item run, isomorphic: see
:func:`canonical`) is written once, as the body of a loop over its k copies:

* every value that crosses a copy (an input read from outside it, an output
  read outside it) lives in ``work`` (the template slots, after everything
  else the function uses: ``@TW@`` in the returned items, which the caller
  replaces by the slot base), indexed by ``a + b*i_`` where the copies' slots
  are affine in the copy number, else through a static index table;
* the states, inputs, parameters and ``work``/``dx``/``y`` elements the copies
  read or write are indexed the same way;
* float literals stay literal when all copies share them, else they come from
  a static table per run (the same decimal text, so the same double);
* locals defined before the run are stored into their slot just before the
  loop, locals that later plain statements read are loaded from their slot
  after it.

Before the runs are searched, each sin/cos of the inputs that several items
compute has become one local (``c._hoist_trig``), so that a loop over the links
computes each angle once.  Each statement keeps its expression text, with only its operands' names
changed, so the program computes the same IEEE operations in the same order
for every value: the derivatives are bitwise equal to the unrolled program's
(``tests/test_c_template.py``).  Only one-line ``const double`` definitions
and one-line stores into ``work``, ``dx`` or ``y`` whose operands are
double locals, arrays of the contract or literals take part; everything else
(braced blocks, flags, comments) stays as it is and cuts runs.

Measured (docs/benchmarks.md, "Per-kind code (issue 9)"): on the identical
chains N = 32 / 64 the C halves (36.5 k to 17.0 k lines, 76.0 k to 37.6 k),
so do gcc's time and the machine code (1.83 MB to 0.90 MB at N = 64), and
the right-hand side is 1.4x / 2.0-2.5x faster (2.40x pinocchio's ABA at N = 64
instead of 4.69x); for N <= 16 and ``robots/mobile_manipulator.bg`` (whose
repeats are short) it changes nothing beyond noise.  Re-measured on the main
of 07:30 UTC (same section): chains N = 32 / 64 1.4x / 1.7-2.1x faster, N = 8, 16
and the 18-DOF robot (<= 6 k items) 2-7% slower, the 56-DOF robot (33 k
items) equal; hence on by size (:data:`MIN_PROGRAM`).
"""
from __future__ import annotations

import heapq
import os
import re

import numpy as np

__all__ = ["ENABLED", "MIN_PROGRAM", "enabled", "rewrite", "find_runs", "canonical", "shape", "tandem_repeats", "BASE"]

#: whether the C backend writes repeated runs as loops when ``$BONDGRAPH_C_TEMPLATE`` is not set:
#: True / False for every function, None (the default) by size (:data:`MIN_PROGRAM`)
ENABLED: bool | None = None
#: by default a function is rewritten when it has at least this many items (statements or braced
#: blocks, before chunking).  docs/benchmarks.md "Per-kind code": the functions that gain
#: (chains N = 32, 64: 25 k, 52 k items of bg_derivatives) or are equal (assistant.bg, 33 k)
#: are above it, those that lose 2-7% (chains N = 8, 16, mobile_manipulator.bg: <= 6 k) below
MIN_PROGRAM = 12000
#: a run is looped only if copies x period is at least this many items
#: (chain N = 64, docs/benchmarks.md "Per-kind code": period >= 2 and >= 8 items 57.9 us;
#: period >= 1: 61.1 us, >= 1 and >= 4 items: 59.9 us; >= 3 and >= 16 items: 65.8 us; unrolled 126.8 us)
MIN_ITEMS = 8
#: ... and its period at least this many items (period-1 runs, the LU row updates of the
#: structured solve, need an index per operand per copy: as much data as the code they replace)
MIN_PERIOD = 2
#: the longest period searched
MAX_PERIOD = 600
#: the placeholder of the first template slot in ``work`` (the caller substitutes it)
BASE = "@TW@"

#: a float literal as the C printer writes it (``repr`` of a double)
FLOAT = re.compile(r"(?<![\w.])(?:\d+\.\d*|\.\d+|\d+(?=[eE]))(?:[eE][-+]?\d+)?")
#: the emitter's locals (``c._LOCAL``) and array elements
NAME = re.compile(r"\b(?:v\d+|b\d+pd\d+|b\d+_[a-z]+\d+(?:_\d+)?)\b|\b([A-Za-z_]\w*)\[(\d+)\]")
_DEF = re.compile(r"    const double (v\d+|b\d+pd\d+|b\d+_[a-z]+\d+(?:_\d+)?) = (.*);$")
_STORE = re.compile(r"    (work|dx|y)\[(\d+)\] = (.*);$")
_IDENT = re.compile(r"\b[A-Za-z_]\w*\b")
#: arrays a loop body may index (G: the tangent slots of chunked functions)
ARRAYS = frozenset({"x", "u", "p", "work", "dx", "y", "G"})
_WORDS = frozenset({"t", "NAN", "INFINITY"})


def enabled(n_items: int | None = None) -> bool:
    """Whether to rewrite a function of ``n_items`` items.

    ``$BONDGRAPH_C_TEMPLATE`` when set (``1``: on, anything else: off), else
    :data:`ENABLED` when not None, else ``n_items >= MIN_PROGRAM`` (False
    when ``n_items`` is not given).
    """
    env = os.environ.get("BONDGRAPH_C_TEMPLATE", "").strip()
    if env:
        return env == "1"
    if ENABLED is not None:
        return bool(ENABLED)
    return n_items is not None and n_items >= MIN_PROGRAM


def shape(item: str) -> str:
    """The item with locals, array indices and float literals blanked (equal shapes may be isomorphic)."""
    s = FLOAT.sub("F", item)
    return NAME.sub(lambda m: "L" if m.group(1) is None else m.group(1) + "[]", s)


def _parse(item: str, doubles: set):
    """(kind, defined name or store target, body) of a templatable item, else None."""
    if "\n" in item or "/*" in item or "{" in item:
        return None
    m = _DEF.match(item)
    if m:
        kind, target, body = "def", m.group(1), m.group(2)
    else:
        m = _STORE.match(item)
        if not m:
            return None
        kind, target, body = "store", f"{m.group(1)}[{m.group(2)}]", m.group(3)
    rest = NAME.sub(" ", FLOAT.sub(" ", body))
    for w in _IDENT.finditer(rest):
        if w.group(0) in _WORDS:
            continue
        if rest[w.end():].lstrip().startswith("("):
            continue  # a function
        return None
    for mt in NAME.finditer(body):
        if mt.group(1) is None:
            if mt.group(0) not in doubles:
                return None
        elif mt.group(1) not in ARRAYS:
            return None
    return kind, target, body


def canonical(parsed: list) -> tuple[str, list, list, list]:
    """(canonical text, externals, float literals, defined names) of a run of parsed items.

    Locals defined in the run become ``@d<n>`` by order of definition, every
    other operand (earlier locals, array elements, store targets) ``@e<n>:<kind>``
    by first appearance (kind ``L`` for a local, else the array's name),
    float literals ``@c`` by position.  Runs with equal texts are isomorphic.
    """
    defined: dict = {}
    ext: dict = {}
    floats: list = []
    out = []

    def name(mt):
        n = mt.group(0)
        if n in defined:
            return defined[n]
        if n not in ext:
            ext[n] = f"@e{len(ext)}:{'L' if mt.group(1) is None else mt.group(1)}"
        return ext[n]

    def flt(mt):
        floats.append(mt.group(0))
        return "@c"

    for kind, target, body in parsed:
        text = NAME.sub(name, FLOAT.sub(flt, body))
        if kind == "def":
            defined[target] = f"@d{len(defined)}"
            out.append(f"{defined[target]}={text}")
        else:
            out.append(f"{NAME.sub(name, target)}<={text}")
    return "\n".join(out), list(ext.items()), floats, list(defined)


def tandem_repeats(keys: np.ndarray, free: np.ndarray, max_period: int):
    """Candidates (cover, start, period, copies): stretches where keys[i] == keys[i + p], all free."""
    out = []
    for p in range(1, min(max_period, len(keys) // 2) + 1):
        eq = (keys[:-p] == keys[p:]) & free[:-p] & free[p:]
        if not eq.any():
            continue
        d = np.diff(np.concatenate(([0], eq.astype(np.int8), [0])))
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            k = (b - a + p) // p
            if k >= 2:
                out.append((k * p, int(a), p, int(k)))
    return out


def find_runs(items: list[str], *, min_items: int | None = None, min_period: int | None = None,
              max_period: int | None = None, parsed: list | None = None,
              memo: dict | None = None) -> list[tuple[int, int, int]]:
    """Non-overlapping runs (start, period, copies) of isomorphic copies, greedily by items covered.

    The limits default to :data:`MIN_ITEMS`, :data:`MIN_PERIOD`, :data:`MAX_PERIOD` (read at the call).
    """
    min_items = MIN_ITEMS if min_items is None else min_items
    min_period = MIN_PERIOD if min_period is None else min_period
    max_period = MAX_PERIOD if max_period is None else max_period
    if parsed is None:
        parsed = _parse_all(items)
    memo = {} if memo is None else memo  # (start, period) -> canonical form of that copy
    ids: dict = {}
    keys = np.array([ids.setdefault(shape(it) if pa is not None else ("opaque", i), len(ids))
                     for i, (it, pa) in enumerate(zip(items, parsed))], dtype=np.int64)
    free = np.array([pa is not None for pa in parsed], dtype=bool)
    heap = [(-c, a, p, k) for c, a, p, k in tandem_repeats(keys, free, max_period) if p >= min_period]
    heapq.heapify(heap)
    runs = []
    while heap:
        c, a, p, k = heapq.heappop(heap)
        if -c < min_items:
            break
        ok = [free[a + j * p: a + (j + 1) * p].all() for j in range(k)]
        if not all(ok):
            best, j = None, 0
            while j < k:
                if ok[j]:
                    j0 = j
                    while j < k and ok[j]:
                        j += 1
                    if j - j0 >= 2 and (best is None or j - j0 > best[1]):
                        best = (j0, j - j0)
                else:
                    j += 1
            if best:
                heapq.heappush(heap, (-best[1] * p, a + best[0] * p, p, best[1]))
            continue
        texts = [_form(parsed, a + j * p, p, memo)[0] for j in range(k)]
        groups, cur = [], [0]
        for j in range(1, k):
            if texts[j] == texts[cur[-1]]:
                cur.append(j)
            else:
                groups.append(cur)
                cur = [j]
        groups.append(cur)
        g = max(groups, key=len)
        if len(g) < k:
            if len(g) >= 2:
                heapq.heappush(heap, (-len(g) * p, a + g[0] * p, p, len(g)))
            continue
        free[a:a + k * p] = False
        if "@e" in texts[0]:  # copies of constants only: nothing to gain, gcc folds them
            runs.append((a, p, k))
    return sorted(runs)


def _form(parsed: list, start: int, p: int, memo: dict):
    key = (start, p)
    if key not in memo:
        memo[key] = canonical(parsed[start:start + p])
    return memo[key]


def _parse_all(items: list[str]) -> list:
    doubles: set = set()
    parsed = []
    for it in items:
        pa = _parse(it, doubles)
        parsed.append(pa)
        m = _DEF.match(it) if "\n" not in it else None
        if m:
            doubles.add(m.group(1))
    return parsed


def _affine(seq: list[int]):
    """(a, b) with seq[i] == a + b*i for all i, else None."""
    a = seq[0]
    b = seq[1] - seq[0] if len(seq) > 1 else 0
    return (a, b) if all(v == a + b * i for i, v in enumerate(seq)) else None


def _index(expr_base: str, seq: list[int], table: list) -> str:
    ab = _affine(seq)
    if ab is not None:
        a, b = ab
        return f"{expr_base}[{a}]" if b == 0 else f"{expr_base}[{a} + {b}*i_]"
    table.append(seq)
    return f"{expr_base}[I_[i_][{len(table) - 1}]]"


_LOCAL = re.compile(r"\b(?:v\d+|b\d+pd\d+|b\d+_[a-z]+\d+(?:_\d+)?)\b")


def rewrite(items: list[str], runs: list | None = None) -> tuple[list[str], int, list]:
    """``items`` with every run of :func:`find_runs` written as one loop.

    Every local that crosses a loop (an output of a copy read outside it, or a
    local of a plain item read by a copy) gets a template slot: its defining
    item stores it there (``work[@TW@ + s] = ...``) and every plain item reads
    it from there, so no copy-in or copy-out statements are needed.  Returns
    (new items, number of template slots in ``work`` from ``@TW@`` on, the
    runs used).
    """
    parsed = _parse_all(items)
    memo: dict = {}
    if runs is None:
        runs = find_runs(items, parsed=parsed, memo=memo)
    if not runs:
        return items, 0, []
    readers: dict = {}
    for i, it in enumerate(items):
        for mt in _LOCAL.finditer(it):
            readers.setdefault(mt.group(0), []).append(i)
    slots: dict = {}  # local -> its template slot (its value lives in work[@TW@ + slot])
    plans = []
    for a, p, k in runs:
        forms = [_form(parsed, a + j * p, p, memo) for j in range(k)]
        defs0 = forms[0][3]
        outs = []
        for d in range(len(defs0)):
            for j in range(k):
                lo, hi = a + j * p, a + (j + 1) * p
                if any(i < lo or i >= hi for i in readers.get(forms[j][3][d], ())):
                    outs.append(d)
                    break
        for j in range(k):
            for d in outs:
                slots[forms[j][3][d]] = len(slots)
        for e, (_, tag) in enumerate(forms[0][1]):
            if tag.endswith(":L"):
                for f in forms:
                    slots.setdefault(f[1][e][0], len(slots))
        plans.append((a, p, k, forms, outs))

    def mem(text: str) -> str:
        return _LOCAL.sub(lambda m: f"work[{BASE} + {slots[m.group(0)]}]" if m.group(0) in slots else m.group(0),
                          text)

    out: list[str] = []
    pos = 0
    for a, p, k, forms, outs in plans:
        for it in items[pos:a]:
            m = _DEF.match(it) if "\n" not in it else None
            if m and m.group(1) in slots:
                out.append(f"    work[{BASE} + {slots[m.group(1)]}] = {mem(m.group(2))};")
            else:
                out.append(mem(it))
        pos = a + k * p
        out.append(_loop(p, k, forms, outs, slots))
    for it in items[pos:]:
        m = _DEF.match(it) if "\n" not in it else None
        if m and m.group(1) in slots:
            out.append(f"    work[{BASE} + {slots[m.group(1)]}] = {mem(m.group(2))};")
        else:
            out.append(mem(it))
    return out, len(slots), runs


def _loop(p: int, k: int, forms: list, outs: list, slots: dict) -> str:
    """The loop over the k copies of a run (one item)."""
    text0, ext0, floats0, defs0 = forms[0]
    table: list = []
    operand: dict = {}
    for e, (_, tag) in enumerate(ext0):
        key, kind = tag.split(":")
        names = [f[1][e][0] for f in forms]
        if kind == "L":
            operand[key] = _index("W_", [slots[n] for n in names], table)
        else:
            operand[key] = _index(kind, [int(n[n.index("[") + 1:-1]) for n in names], table)
    same_floats = all(f[2] == floats0 for f in forms)
    ci = [0]
    local = {f"@d{d}": f"tq{d}_" for d in range(len(defs0))}

    def lit(m):
        j = ci[0]
        ci[0] += 1
        return floats0[j] if same_floats else f"K_[i_][{j}]"

    def fill(s: str) -> str:
        s = re.sub(r"@c", lit, s)
        return re.sub(r"@[de]\d+(?::\w+)?", lambda m: local.get(m.group(0)) or operand[m.group(0).split(":")[0]], s)

    body = []
    outset = set(outs)
    for line in text0.split("\n"):
        if not line.startswith("@d"):
            lhs, rhs = line.split("<=", 1)
            body.append(f"        {fill(lhs)} = {fill(rhs)};")
        else:
            lhs, rhs = line.split("=", 1)
            d = int(lhs[2:])
            body.append(f"        const double tq{d}_ = {fill(rhs)};")
            if d in outset:
                body.append(f"        {_index('W_', [slots[f[3][d]] for f in forms], table)} = tq{d}_;")
    head = []
    if table:
        rows = ", ".join("{" + ", ".join(str(t[j]) for t in table) + "}" for j in range(k))
        head.append(f"static const int I_[{k}][{len(table)}] = {{{rows}}};")
    if not same_floats:
        rows = ", ".join("{" + ", ".join(f[2]) + "}" for f in forms)
        head.append(f"static const double K_[{k}][{len(floats0)}] = {{{rows}}};")
    return "\n".join([f"    {{ /* template: {k} copies of {p} items */ " + " ".join(head),
                      f"    double *W_ = work + {BASE}; (void)W_;",
                      f"    for (int i_ = 0; i_ < {k}; ++i_) {{"] + body + ["    } }"])

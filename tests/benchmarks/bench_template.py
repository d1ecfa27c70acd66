"""How much of the generated C is the same code repeated per instance (issue 9, "emit less code").

Run:  python tests/benchmarks/bench_template.py [--sizes 16 64] [--robot robots/mobile_manipulator.bg ...]
                                                [--show N]

For each model the function-scope items of ``bg_derivatives`` are taken as
``generate_c(system, jacobian=False)`` writes them (the emitter's lines, before
chunking: captured at ``c._check_flushed``; one item is one statement or one
braced block).  Each item is canonicalised alone (its *shape*: locals -> ``L``,
``x[3]`` -> ``x[]``, float literals -> ``F``) and then, for runs of items, with
the locals it defines renamed by order of definition, every other name
(locals of earlier items, ``x[..]``, ``u[..]``, ``work[..]``, ...) renamed by
first appearance and float literals replaced by positional slots.  Two runs
are *isomorphic* when their canonical texts are equal: one C function (or one
loop body) could compute both, given each instance's inputs, outputs and
constants.

Templates are found greedily: for every period p (1 ... ``--max-period``) the
maximal stretches where item i and item i + p have the same shape give tandem
repeats (k >= 2 consecutive copies of a p-item run); each candidate is then
checked copy by copy with the full canonical form, and the one that covers the
most items is taken, its items marked, and the search repeated.  Printed per
model: items, items covered by repeated templates (share), the number of
templates and their (period, copies), and the distinct float vectors per
template (1: the instances share their constants).
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))

#: a float literal as the C printer writes it (``_c_double``/sympy): digits with a point or exponent
FLOAT = re.compile(r"(?<![\w.])(?:\d+\.\d*|\.\d+|\d+(?=[eE]))(?:[eE][-+]?\d+)?")
#: names that are program values: C locals of the emitter and array elements
NAME = re.compile(r"\b(?:v\d+|b\d+pd\d+|b\d+_[a-z]+\d+(?:_\d+)?)\b|\b[A-Za-z_]\w*\[\d+\]")
DEF = re.compile(r"\s*(?:const )?double (\w+) = ")


def capture_items(system) -> dict:
    """{function name: its list of items}, as ``generate_c(system, jacobian=False)`` emits them."""
    from bondgraph.codegen import c as cgen

    got: dict = {}
    orig = cgen._check_flushed

    def spy(em, where):
        got[where] = list(em.lines)
        return orig(em, where)

    cgen._check_flushed = spy
    try:
        cgen.generate_c(system, jacobian=False)
    finally:
        cgen._check_flushed = orig
    return got


def shape(item: str) -> str:
    s = FLOAT.sub("F", item)
    s = NAME.sub(lambda m: "L" if "[" not in m.group(0) else m.group(0).split("[")[0] + "[]", s)
    return s


def canonical(items: list[str]) -> tuple[str, list[str], list[str]]:
    """(canonical text, external names by first appearance, float literals in order) of a run."""
    defined: dict = {}
    ext: dict = {}
    floats: list = []
    out = []
    for it in items:
        m = DEF.match(it) if "\n" not in it else None
        body = it[m.end():] if m else it

        def name(mt):
            n = mt.group(0)
            if n in defined:
                return defined[n]
            if n not in ext:
                ext[n] = f"@e{len(ext)}"
            return ext[n]

        def flt(mt):
            floats.append(mt.group(0))
            return "@c"

        body = NAME.sub(name, FLOAT.sub(flt, body))
        if m:
            defined[m.group(1)] = f"@d{len(defined)}"
            out.append(f"D{defined[m.group(1)]}={body}")
        else:
            out.append(body)
    return "\n".join(out), list(ext), floats


def _candidates(s: np.ndarray, free: np.ndarray, max_period: int, lo: int = 0, hi: int | None = None):
    """Tandem repeats (cover, start, period, copies) of shapes ``s`` inside the free range [lo, hi)."""
    hi = len(s) if hi is None else hi
    out = []
    for p in range(1, min(max_period, (hi - lo) // 2) + 1):
        seg = s[lo:hi]
        fr = free[lo:hi]
        eq = (seg[:-p] == seg[p:]) & fr[:-p] & fr[p:]
        if not eq.any():
            continue
        d = np.diff(np.concatenate(([0], eq.astype(np.int8), [0])))
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            k = (b - a + p) // p
            if k >= 2:
                out.append((k * p, lo + int(a), p, int(k)))
    return out


def templates(items: list[str], max_period: int = 600, min_items: int = 2) -> list[dict]:
    """Greedy cover of ``items`` by tandem repeats of isomorphic runs (see the module docstring)."""
    import heapq

    shapes = [shape(it) for it in items]
    ids: dict = {}
    s = np.array([ids.setdefault(x, len(ids)) for x in shapes], dtype=np.int64)
    n = len(s)
    free = np.ones(n, dtype=bool)
    heap = [(-c, a, p, k) for c, a, p, k in _candidates(s, free, max_period)]
    heapq.heapify(heap)
    found = []
    while heap:
        c, a, p, k = heapq.heappop(heap)
        if -c < min_items:
            break
        if not free[a:a + k * p].all():
            # shrink to the longest free stretch of whole copies and try again later
            best = None
            j = 0
            while j < k:
                if free[a + j * p: a + (j + 1) * p].all():
                    j0 = j
                    while j < k and free[a + j * p: a + (j + 1) * p].all():
                        j += 1
                    if j - j0 >= 2 and (best is None or j - j0 > best[1]):
                        best = (j0, j - j0)
                else:
                    j += 1
            if best:
                heapq.heappush(heap, (-best[1] * p, a + best[0] * p, p, best[1]))
            continue
        forms = [canonical(items[a + j * p: a + (j + 1) * p]) for j in range(k)]
        runs, cur = [], [0]
        for j in range(1, k):
            if forms[j][0] == forms[cur[-1]][0]:
                cur.append(j)
            else:
                runs.append(cur)
                cur = [j]
        runs.append(cur)
        run = max(runs, key=len)
        if len(run) < k:  # not all copies isomorphic: retry with the best consecutive run
            if len(run) >= 2:
                heapq.heappush(heap, (-len(run) * p, a + run[0] * p, p, len(run)))
            continue
        free[a:a + k * p] = False
        consts = {tuple(f[2]) for f in forms}
        found.append({"start": a, "period": p, "copies": k, "items": k * p,
                      "lines": sum(it.count("\n") + 1 for it in items[a:a + k * p]),
                      "externals": len(forms[0][1]), "floats": len(forms[0][2]),
                      "distinct_constants": len(consts)})
    return found


def report(label: str, items: list[str], show: int) -> dict:
    t0 = time.process_time()
    found = templates(items)
    cov = sum(f["items"] for f in found)
    lines = sum(it.count("\n") + 1 for it in items)
    covl = sum(f["lines"] for f in found)
    body = sum(f["period"] for f in found)  # items a per-template emission keeps
    rec = {"model": label, "items": len(items), "lines": lines, "covered_items": cov, "covered_lines": covl,
           "templates": len(found), "template_items": body,
           "after_items": len(items) - cov + body, "cpu": time.process_time() - t0}
    print(f"{label}: {len(items)} items ({lines} lines); covered by {len(found)} repeated templates: "
          f"{cov} items ({100 * cov / max(1, len(items)):.1f}%), {covl} lines ({100 * covl / max(1, lines):.1f}%); "
          f"template bodies {body} items -> a per-template program of about {rec['after_items']} items "
          f"({rec['cpu']:.1f} s)")
    for f in sorted(found, key=lambda f: -f["items"])[:show]:
        print(f"    at item {f['start']:6d}: {f['copies']:3d} copies x {f['period']:4d} items, "
              f"{f['externals']} names in, {f['floats']} floats, {f['distinct_constants']} distinct constant sets")
    return rec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[16, 64])
    ap.add_argument("--robot", nargs="*", default=[str(ROOT / "robots" / "mobile_manipulator.bg")])
    ap.add_argument("--show", type=int, default=8)
    args = ap.parse_args()

    import bondgraph
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations
    from bench_scale import build_chain

    models = [(f"chain N = {n}", lambda n=n: build_chain(n)) for n in args.sizes]
    models += [(Path(r).name, lambda r=r: bondgraph.load_model(Path(r))) for r in args.robot]
    for label, build in models:
        system = derive_equations(assign_causality(build()))
        got = capture_items(system)
        report(label, got["bg_derivatives"], args.show)


if __name__ == "__main__":
    main()

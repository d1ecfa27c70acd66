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

ROOT = Path(__file__).resolve().parents[2]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))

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


def report(label: str, items: list[str], show: int) -> dict:
    """Coverage by all tandem repeats (analysis: every period, no minimum) and by the loops
    :func:`bondgraph.codegen.template.rewrite` writes (its defaults)."""
    from bondgraph.codegen import template as tp

    t0 = time.process_time()
    parsed = tp._parse_all(items)
    runs = tp.find_runs(items, parsed=parsed, min_items=2, min_period=1)
    cpu = time.process_time() - t0
    n = len(items)
    lines = sum(it.count("\n") + 1 for it in items)
    templatable = sum(pa is not None for pa in parsed)
    cov = sum(p * k for _, p, k in runs)
    body = sum(p for _, p, _ in runs)
    print(f"{label}: {n} items ({lines} lines), {templatable} one-line statements ({100 * templatable / n:.1f}%); "
          f"{len(runs)} repeated runs cover {cov} items ({100 * cov / n:.1f}%); their bodies: {body} items, "
          f"so one loop per run leaves about {n - cov + body} items ({100 * (n - cov + body) / n:.1f}%) "
          f"[{cpu:.1f} s]")
    buckets = [(1, 1), (2, 9), (10, 99), (100, 10 ** 9)]
    parts = []
    for lo, hi in buckets:
        sel = [(a, p, k) for a, p, k in runs if lo <= p <= hi]
        parts.append(f"period {lo}-{hi if hi < 10 ** 9 else 'inf'}: {len(sel)} runs, "
                     f"{sum(p * k for _, p, k in sel)} items ({100 * sum(p * k for _, p, k in sel) / n:.1f}%)")
    print("    " + "; ".join(parts))
    for a, p, k in sorted(runs, key=lambda r: -r[1] * r[2])[:show]:
        form = tp.canonical(parsed[a:a + p])
        nfl = {tuple(tp.canonical(parsed[a + j * p:a + (j + 1) * p])[2]) for j in range(k)}
        print(f"    at item {a:6d}: {k:3d} copies x {p:4d} items, {len(form[1])} operands in, "
              f"{len(form[2])} floats, {len(nfl)} distinct constant vectors")
    t0 = time.process_time()
    new, nslots, used = tp.rewrite(items)
    newlines = sum(it.count("\n") + 1 for it in new)
    print(f"    rewrite (MIN_ITEMS={tp.MIN_ITEMS}, MIN_PERIOD={tp.MIN_PERIOD}): {len(used)} loops over "
          f"{sum(p * k for _, p, k in used)} items; {lines} -> {newlines} lines, {nslots} work slots "
          f"[{time.process_time() - t0:.1f} s]")
    return {"model": label, "items": n, "lines": lines, "covered": cov, "body": body, "runs": len(runs),
            "new_lines": newlines}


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

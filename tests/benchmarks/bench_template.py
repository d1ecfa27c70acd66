"""How much of the generated C is the same code repeated per instance (issue 9, "emit less code").

Run:  python tests/benchmarks/bench_template.py [--sizes 16 64] [--robot robots/mobile_manipulator.bg ...]
                                                [--show N] [--measure]

Analysis (default).  For each model the function-scope items of
``bg_derivatives`` are taken as ``generate_c(system, jacobian=False)`` writes
them (the emitter's lines, before chunking: captured at ``c._check_flushed``;
one item is one statement or one braced block).  The search is that of
:mod:`bondgraph.codegen.template`: each one-line statement gets a *shape*
(locals -> ``L``, ``x[3]`` -> ``x[]``, float literals -> ``F``); for every period
p the maximal stretches where item i and item i + p have the same shape give
tandem repeats (k >= 2 consecutive copies of a p-item run); each is checked
copy by copy with the canonical form (locals defined in the run renamed by
order of definition, every other operand by first appearance with its kind,
float literals by position: equal texts = isomorphic runs, one loop body could
compute all copies given each copy's operands and constants) and the runs
covering the most items are taken greedily.  Runs of constants only
(``const double v = 0.0``, no operand) are not counted.  Printed per model: the
items, the one-line statements among them, the items covered by repeated runs
(all periods >= 1, at least 2 items) and by period, the largest runs, and what
``template.rewrite`` (its defaults) makes of the function.

``--measure``: every model is compiled twice in one process, without and with
the loops (``BONDGRAPH_C_TEMPLATE=0``/``1``, each on an empty cache): C lines,
loops, ``.text`` of the library (``size -A``), gcc CPU (``RUSAGE_CHILDREN``)
and flag, a bitwise comparison of the derivatives at 20 random states, and
``CModel.derivatives`` per call from Python, interleaved with pinocchio's
``aba`` when ``import pinocchio`` works (``bench_scale.interleaved``: best of
40 batches of about 2 ms each), then a Markdown table and the growth exponents
over the chains.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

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
    print(f"    default rule: {'on' if n >= tp.MIN_PROGRAM else 'off'} ({n} items, MIN_PROGRAM={tp.MIN_PROGRAM}; "
          f"$BONDGRAPH_C_TEMPLATE overrides)")
    return {"model": label, "items": n, "lines": lines, "covered": cov, "body": body, "runs": len(runs),
            "new_lines": newlines}


def measure(label: str, build, n_links: int | None, path: str | None) -> dict:
    """Unrolled and looped C of one model in one process: lines, gcc CPU, bitwise check, RHS, ABA."""
    import resource
    import subprocess
    import tempfile

    import numpy as np

    from bondgraph.causality import assign_causality
    from bondgraph.codegen import c as cgen
    from bondgraph.equations import derive_equations
    from bench_scale import interleaved, link_chain, pin_check, pin_model

    system = derive_equations(assign_causality(build()))
    rec: dict = {"model": label}
    libs = {}
    for mode in ("0", "1"):
        os.environ["BONDGRAPH_C_TEMPLATE"] = mode
        c0 = time.process_time()
        source = cgen.generate_c(system, jacobian=False)
        gen = time.process_time() - c0
        units = cgen.split_units(source)
        os.environ["BONDGRAPH_CACHE_DIR"] = tempfile.mkdtemp(prefix="bgtpl-")
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        w0 = time.perf_counter()
        n_statements = cgen._count_statements(system)
        so = cgen._compile(source, n_statements, None)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall = time.perf_counter() - w0
        cm = cgen.CModel(system, so, source, symbolic_jacobian_on_demand=False)
        cmd = cgen.compiler_command(n_statements, source.count("\n") if len(units) > 1 else None)
        try:
            text = int(subprocess.run(["size", "-A", str(so)], capture_output=True, text=True).stdout
                       .split(".text")[1].split()[0])
        except (OSError, IndexError, ValueError):
            text = None
        key = "looped" if mode == "1" else "unrolled"
        libs[key] = cm
        rec[key] = {"lines": source.count("\n"), "generate_cpu": gen, "units": len(units),
                    "gcc_cpu": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), "gcc_wall": wall,
                    "opt": next(f for f in cmd if f.startswith("-O")), "text_bytes": text,
                    "loops": source.count("/* template:")}
    os.environ.pop("BONDGRAPH_C_TEMPLATE", None)
    rng = np.random.default_rng(7)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    u0 = np.array([i[2] for i in system.inputs], dtype=float)
    same = 0
    for _ in range(20):
        x = system.initial_state() + rng.uniform(-1, 1, len(system.states))
        u = u0 + rng.uniform(-1, 1, len(u0))
        a = libs["unrolled"].derivatives(0.3, x, u, p)
        b = libs["looped"].derivatives(0.3, x, u, p)
        same += bool(np.array_equal(a, b))
    rec["bitwise_equal_states"] = f"{same}/20"
    x = system.initial_state() + rng.uniform(-0.3, 0.3, len(system.states))
    u = u0 + 1e-3
    cases = {k: (m.derivatives, (0.0, x, u, p), 1) for k, m in libs.items()}
    try:
        import pinocchio as pin
    except ImportError:
        pin = None
    if pin is not None and n_links is not None:
        data = link_chain(n_links)
        pm = pin_model(data)
        rec["pin_check"] = pin_check(data, pm)
        q, v, tau = (rng.uniform(-1, 1, n_links) for _ in range(3))
        cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau), 1)
    elif pin is not None and path is not None:
        try:
            from bondgraph.export.urdf import render_urdf, urdf_tree
            import bondgraph

            pm = pin.buildModelFromXML(render_urdf(urdf_tree(bondgraph.load_model(Path(path)))))
            q = pin.integrate(pm, pin.neutral(pm), rng.uniform(-1, 1, pm.nv))
            v, tau = (rng.uniform(-1, 1, pm.nv) for _ in range(2))
            cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau), 1)
        except Exception as exc:  # noqa: BLE001 (no pinocchio figure for this model, say why)
            rec["pin_note"] = f"{type(exc).__name__}: {exc}"
    best = interleaved(cases)
    for k in libs:
        rec[k]["rhs_us"] = best[k] * 1e6
        if "aba" in best:
            rec[k]["ratio_aba"] = best[k] / best["aba"]
    if "aba" in best:
        rec["aba_us"] = best["aba"] * 1e6
    print(json.dumps(rec), flush=True)
    return rec


def table(recs: list[dict]) -> None:
    print("\n| model | C lines unrolled / looped | loops | .text [kB] unrolled / looped | gcc CPU [s] "
          "unrolled / looped | flag | RHS one call [us] unrolled / looped | ABA [us] | RHS / ABA unrolled / looped "
          "| bitwise equal |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in recs:
        a, b = r["unrolled"], r["looped"]

        def kb(v):
            return "-" if v is None else f"{v / 1e3:,.0f}"

        aba = f"{r['aba_us']:.2f}" if "aba_us" in r else "-"
        ratio = f"{a['ratio_aba']:.2f} / {b['ratio_aba']:.2f}" if "aba_us" in r else "-"
        print(f"| {r['model']} | {a['lines']:,} / {b['lines']:,} | {b['loops']} | {kb(a['text_bytes'])} / "
              f"{kb(b['text_bytes'])} | {a['gcc_cpu']:.1f} / {b['gcc_cpu']:.1f} | {a['opt']} / {b['opt']} | "
              f"{a['rhs_us']:.2f} / {b['rhs_us']:.2f} | {aba} | {ratio} | {r['bitwise_equal_states']} |")
    chains = [r for r in recs if r["model"].startswith("chain")]
    if len(chains) >= 2:
        ns = np.log([int(r["model"].split()[-1]) for r in chains])
        for k in ("unrolled", "looped"):
            for f in ("rhs_us", "lines", "gcc_cpu"):
                ys = np.log([r[k][f] for r in chains])
                print(f"growth of {f} ({k}): N^{np.polyfit(ns, ys, 1)[0]:.2f}")
        if all("aba_us" in r for r in chains):
            ys = np.log([r["aba_us"] for r in chains])
            print(f"growth of ABA: N^{np.polyfit(ns, ys, 1)[0]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[16, 64])
    ap.add_argument("--robot", nargs="*", default=[str(ROOT / "robots" / "mobile_manipulator.bg")])
    ap.add_argument("--show", type=int, default=8)
    ap.add_argument("--measure", action="store_true",
                    help="build every model unrolled and looped; lines, gcc, bitwise check, RHS, ABA")
    args = ap.parse_args()

    import bondgraph
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations
    from bench_scale import build_chain

    models = [(f"chain N = {n}", lambda n=n: build_chain(n), n, None) for n in args.sizes]
    models += [(Path(r).name, lambda r=r: bondgraph.load_model(Path(r)), None, r) for r in args.robot]
    if args.measure:
        table([measure(*m) for m in models])
        return
    for label, build, _, _ in models:
        system = derive_equations(assign_causality(build()))
        got = capture_items(system)
        report(label, got["bg_derivatives"], args.show)


if __name__ == "__main__":
    main()

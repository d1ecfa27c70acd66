"""Benchmark of the structured block solve (issue 9): RHS per call, dense vs structured.

Run:  python tests/benchmarks/bench_block_solve.py [--sizes 4 8 16 32 64] [--dense-max 32]
      [--pivoting static|block]

The chains are those of ``bench_scale.py`` (N identical 3D links with full
inertia tensors and off-axis COMs, torque-driven).  For each N the same
equation system is compiled to C twice: with the default dense solve of the
mass-matrix block (``blocksolve.MODE = "dense"``) and with the structured one
(``"structured"``: local tears, static sparse LU).  Both are checked against
each other at random states (max relative difference printed), then
``CModel.derivatives`` is timed per call from Python, interleaved with
pinocchio's ABA on the same chain when ``import pinocchio`` works (best of 40
batches of about 2 ms each, as in ``bench_scale.py``).  The dense build is
skipped above ``--dense-max`` (its gcc time grows steeply).  The compiled
libraries are cached (``BONDGRAPH_CACHE_DIR``), so a second run skips gcc.

Growth exponents are log-log least-squares slopes over N >= 8.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE))

from bench_scale import build_chain, interleaved, link_chain, pin_model, slope  # noqa: E402


def compile_both(system, dense: bool):
    from bondgraph.codegen import blocksolve
    from bondgraph.codegen.c import compile_c_model

    out = {}
    for mode in (("dense", "structured") if dense else ("structured",)):
        blocksolve.MODE = mode
        for b in system.blocks:
            b.__dict__.pop("_plan", None)
        t0 = time.perf_counter()
        out[mode] = compile_c_model(system)
        out[mode + "_build"] = time.perf_counter() - t0
        out[mode + "_lines"] = out[mode].source.count("\n")
        out[mode + "_plan"] = [blocksolve.plan_for(b) for b in system.blocks if b.linear]
    blocksolve.MODE = "auto"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--dense-max", type=int, default=32)
    ap.add_argument("--pivoting", choices=["static", "block"], default=None,
                    help="the structured solve's pivoting (blocksolve.PIVOTING; default: its default)")
    args = ap.parse_args()
    if args.pivoting:
        from bondgraph.codegen import blocksolve

        blocksolve.PIVOTING = args.pivoting
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations

    try:
        import pinocchio as pin
    except ImportError:
        pin = None
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, load average {os.getloadavg()}, "
          f"python {sys.version.split()[0]}, pinocchio {pin.__version__ if pin else 'not available'}")
    rows = []
    for n in args.sizes:
        system = derive_equations(assign_causality(build_chain(n)))
        dense = n <= args.dense_max
        cm = compile_both(system, dense)
        plan = next((p for p in cm["structured_plan"] if p is not None), None)
        rng = np.random.default_rng(1)
        p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
        worst = 0.0
        if dense:
            for _ in range(20):
                x = system.initial_state() + rng.uniform(-1, 1, len(system.states))
                u = rng.uniform(-1, 1, len(system.inputs))
                a, b = cm["structured"].derivatives(0.0, x, u, p), cm["dense"].derivatives(0.0, x, u, p)
                worst = max(worst, float(np.abs(a - b).max() / np.abs(b).max()))
        x = system.initial_state() + rng.uniform(-0.3, 0.3, len(system.states))
        u = np.array([i[2] for i in system.inputs], dtype=float) + 1e-3
        cases = {"structured": (cm["structured"].derivatives, (0.0, x, u, p), 1)}
        if dense:
            cases["dense"] = (cm["dense"].derivatives, (0.0, x, u, p), 1)
        if pin is not None:
            pm = pin_model(link_chain(n))
            q, v, tau = (rng.uniform(-1, 1, n) for _ in range(3))
            cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau), 1)
        best = interleaved(cases)
        row = dict(n=n, local=plan.block.size if plan else None, groups=plan.groups if plan else None,
                   diff=worst if dense else None, **{k: best.get(k) for k in ("dense", "structured", "aba")},
                   lines_s=cm["structured_lines"], lines_d=cm.get("dense_lines"),
                   build_s=cm["structured_build"], build_d=cm.get("dense_build"))
        rows.append(row)
        print(row, file=sys.stderr, flush=True)

    def us(v):
        return "-" if v is None else f"{v * 1e6:.2f}"

    print("\n| N | local tears (groups) | C lines dense / structured | RHS dense [us] | RHS structured [us] "
          "| pinocchio ABA [us] | dense / ABA | structured / ABA | max rel. difference |")
    print("|" + " --- |" * 9)
    for r in rows:
        ratio_d = f"{r['dense'] / r['aba']:.2f}" if r["dense"] and r["aba"] else "-"
        ratio_s = f"{r['structured'] / r['aba']:.2f}" if r["aba"] else "-"
        print(f"| {r['n']} | {r['local']} ({r['groups']}) | {r['lines_d'] or '-'} / {r['lines_s']} | {us(r['dense'])} "
              f"| {us(r['structured'])} | {us(r['aba'])} | {ratio_d} | {ratio_s} "
              f"| {'-' if r['diff'] is None else format(r['diff'], '.1e')} |")
    big = [r for r in rows if r["n"] >= 8]
    if len(big) >= 2:
        ns = [r["n"] for r in big]
        print(f"\ngrowth over N = {ns}: structured {slope(ns, [r['structured'] for r in big]):.2f}", end="")
        if all(r["aba"] for r in big):
            print(f", pinocchio ABA {slope(ns, [r['aba'] for r in big]):.2f}", end="")
        dn = [r for r in big if r["dense"]]
        if len(dn) >= 2:
            print(f", dense {slope([r['n'] for r in dn], [r['dense'] for r in dn]):.2f} over "
                  f"N = {[r['n'] for r in dn]}", end="")
        print()
    print(f"# finished {time.strftime('%H:%M:%S')}, load average {os.getloadavg()}")


if __name__ == "__main__":
    main()

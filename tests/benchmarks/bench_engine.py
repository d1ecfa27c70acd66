"""Engine benchmarks: prints tables; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_engine.py [--quick]
      python tests/benchmarks/bench_engine.py --derivation [--against OTHER_CHECKOUT] [--repeat K]
      python tests/benchmarks/bench_engine.py --same-as OTHER_CHECKOUT

* RC ladder of n sections: time to equations (causality + equations) and a
  10 s simulation; growth exponent fitted on log-log.
* The simple DC motor BondGraphTools was timed on (V=1, Ra=1, La=0.5, K=0.01,
  J=0.01, b=0.1): a warm 10 s simulation; the thesis motor separately.
* Serial chain of N 3D rigid links: time to equations and the cost of one
  right-hand-side evaluation per backend.

``--derivation`` (issue 9) measures only the time to equations, each case in
its own child process: CPU time (``time.process_time``) of building the model
with the Python API, and of ``assign_causality`` + ``derive_equations``, after
a warm-up on small models (lazy imports) and with the sympy cache cleared.
Cases: RC ladders n = 100, 1000, 3000, the identical-link chains of
``bench_scale.py`` N = 16, 32, 64 and ``robots/hand.bg`` (loaded, so its
"build" is the elaboration).  ``--against DIR`` runs every case with the
``bondgraph`` of another checkout too (e.g. the commit before a change,
``git worktree add`` or ``git archive``), alternating the two K times
(``--repeat``, default 2) so that both see the same load; the best of the K
is printed.

``--same-as DIR`` checks that a change to the engine kept the derived
equations: it derives every ``.bg`` model under ``robots/``, ``library/``,
``tests/bg/`` and ``tests/cli_models/`` and a few built in Python with both
engines (same ``PYTHONHASHSEED``, so that set orders agree) and compares the
equations, the sorted programs (blocks, tears, partials), the states, inputs
and outputs, and the error messages, by ``srepr``.

These are measurements, not tests: the machines are shared and noisy, so
compare ratios taken in one run.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

if __name__ == "__main__" and not {"--derivation-child", "--same-child"} & set(sys.argv):
    # run as a script from a checkout; imported by tests, the installed package.  A derivation
    # child takes bondgraph from its PYTHONPATH (this checkout or the one it is compared with).
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bondgraph.causality import assign_causality  # noqa: E402
from bondgraph.equations import derive_equations, compile_model  # noqa: E402
from bondgraph.model import Model  # noqa: E402
from bondgraph.simulate import SolverOptions, compile_backend, simulate  # noqa: E402


def ladder(n: int) -> Model:
    m = Model(f"ladder{n}")
    prev = m.junction1("j0")
    m.bond(m.Se("U", 1.0), prev)
    for k in range(n):
        m.bond(prev, m.R(f"R{k}", 1.0))
        node = m.junction0(f"n{k}")
        m.bond(prev, node)
        m.bond(node, m.C(f"C{k}", 1.0))
        if k < n - 1:
            nxt = m.junction1(f"j{k + 1}")
            m.bond(node, nxt)
            prev = nxt
    m.output("v_end", m.effort(node))
    return m


def simple_motor() -> Model:
    m = Model("simple_motor")
    u = m.input("V", 1.0)
    je = m.junction1("e")
    m.bond(m.Se("V_src", u), je)
    m.bond(je, m.R("Ra", 1.0))
    m.bond(je, m.I("La", 0.5))
    gy = m.GY("K", 0.01)
    m.bond(je, gy)
    jm = m.junction1("m")
    m.bond(gy, jm)
    m.bond(jm, m.I("J", 0.01))
    m.bond(jm, m.R("b", 0.1))
    m.output("omega", m.flow(jm))
    return m


def chain(n: int, seed: int = 1) -> Model:
    from bondgraph.mechanics import add_serial_chain
    from bondgraph.reference import random_chain

    m = Model(f"chain{n}")
    taus = [m.input(f"tau{i + 1}") for i in range(n)]
    add_serial_chain(m, random_chain(n, seed), torques=taus)
    return m


def timed(fn, *a, repeat: int = 1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*a)
        best = min(best, time.perf_counter() - t0)
    return best, out


def to_equations(model_fn, n, with_build: bool = False):
    t0 = time.perf_counter()
    m = model_fn(n)
    t1 = time.perf_counter()
    system = derive_equations(assign_causality(m))
    t2 = time.perf_counter()
    return (t2 - t0 if with_build else t2 - t1), system


def slope(ns, ts):
    ns, ts = np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float))
    return np.polyfit(ns, ts, 1)[0]


def rhs_cost(system, backend):
    model = compile_backend(system, backend)
    x = system.initial_state() + 0.1
    u = np.array([i[2] for i in system.inputs], dtype=float)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    f = model.derivatives
    f(0.0, x, u, p)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        f(0.0, x, u, p)
    return (time.perf_counter() - t0) / n


def backends():
    out = ["numpy"]
    try:
        from bondgraph.codegen.c import compile_c_model  # noqa: F401

        out.append("c")
    except ImportError:
        pass
    return out


DERIVATION_CASES = [("ladder", 100), ("ladder", 1000), ("ladder", 3000),
                    ("chain", 16), ("chain", 32), ("chain", 64), ("hand", 16)]


def derivation_child(kind: str, n: int) -> None:
    """One time-to-equations case in this (fresh) process; prints a JSON line."""
    import gc
    import json

    import bondgraph  # noqa: F401  (sizes the sympy cache before sympy loads)
    from sympy.core.cache import clear_cache

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_scale import build_chain

    root = Path(__file__).resolve().parents[2]
    derive_equations(assign_causality(build_chain(1)))  # warm-up: lazy imports
    derive_equations(assign_causality(ladder(2)))
    clear_cache()
    gc.collect()
    build = {"ladder": lambda: ladder(n), "chain": lambda: build_chain(n),
             "hand": lambda: bondgraph.load_model(root / "robots" / "hand.bg")}[kind]
    c0 = time.process_time()
    m = build()
    c1 = time.process_time()
    system = derive_equations(assign_causality(m))
    c2 = time.process_time()
    print(json.dumps({"build": c1 - c0, "equations": c2 - c1, "steps": len(system.program),
                      "engine": str(Path(sys.modules["bondgraph"].__file__).parents[1])}), flush=True)


def derivation(against: str | None, repeat: int) -> None:
    import json
    import os
    import subprocess

    here = str(Path(__file__).resolve().parents[2])
    trees = [("this", here)] + ([("other", str(Path(against).resolve()))] if against else [])
    print(f"# time to equations, CPU [s], best of {repeat}; engines: "
          + ", ".join(f"{k} = {v}" for k, v in trees))
    try:
        print(f"# load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    except OSError:
        pass
    head = f"{'model':>12} {'steps':>6} " + " ".join(
        f"{k + ' build':>12} {k + ' eqs':>10} {k + ' total':>12}" for k, _ in trees)
    print(head)
    for kind, n in DERIVATION_CASES:
        best = {k: None for k, _ in trees}
        for _ in range(repeat):
            for k, tree in trees:
                env = dict(os.environ, PYTHONPATH=tree)
                out = subprocess.run([sys.executable, __file__, "--derivation-child", kind, str(n)],
                                     env=env, capture_output=True, text=True, cwd=tree)
                if out.returncode:
                    raise SystemExit(f"{kind} {n} with {tree} failed:\n{out.stderr}")
                r = json.loads(out.stdout.strip().splitlines()[-1])
                if not r["engine"].startswith(tree):
                    raise SystemExit(f"the child imported bondgraph from {r['engine']}, not {tree}")
                r["total"] = r["build"] + r["equations"]
                if best[k] is None or r["total"] < best[k]["total"]:
                    best[k] = r
        name = f"{kind} {n}" if kind != "hand" else "hand.bg"
        print(f"{name:>12} {best['this']['steps']:>6} " + " ".join(
            f"{best[k]['build']:>12.3f} {best[k]['equations']:>10.3f} {best[k]['total']:>12.3f}" for k, _ in trees),
            flush=True)
    try:
        print(f"# load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    except OSError:
        pass


def _same_models() -> dict:
    import glob

    root = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(root / "tests"))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bondgraph
    import test_engine as te
    from bench_scale import build_chain

    models = {}
    for pattern in ("robots/*.bg", "library/*.bg", "tests/bg/*.bg", "tests/bg/roundtrip/*.bg", "tests/cli_models/*.bg"):
        for f in sorted(glob.glob(str(root / pattern))):
            models[str(Path(f).relative_to(root))] = lambda f=f: bondgraph.load_model(f)
    models.update({
        "rlc": te.rlc_model, "thesis dc motor": te.dc_motor_model, "simple dc motor": simple_motor,
        "wheatstone": lambda: te.wheatstone([1, 2, 3, 4, 5]),
        "wheatstone nonlinear": lambda: te.wheatstone([1, 2, 3, 4, 5], law5=lambda f: f + f ** 3),
        "ladder 50": lambda: ladder(50), "random chain 4": lambda: chain(4), "identical chain 3": lambda: build_chain(3),
    })
    return models


def same_child(out: str) -> None:
    """Derive the models of ``_same_models`` with the engine on PYTHONPATH; pickle their srepr."""
    import pickle

    import sympy as sp

    from bondgraph.equations import Assign

    r = sp.srepr
    res = {}
    for name, fn in _same_models().items():
        try:
            s = compile_model(fn())
        except Exception as e:  # an error is part of what must not change
            res[name] = ("error", type(e).__name__, str(e))
            continue
        prog = []
        for st in s.program:
            if isinstance(st, Assign):
                prog.append(("A", r(st.symbol), r(st.expr), st.origin))
            else:
                prog.append(("B", [r(x) for x in st.tears], [(r(a.symbol), r(a.expr)) for a in st.inner],
                             [r(x) for x in st.residuals],
                             [[(r(a), r(d)) for a, d in p] for p in st.partials + st.res_partials], st.linear))
        res[name] = ("ok", prog, [(r(e.owner), r(e.expr), e.kind, e.origin) for e in s.equations],
                     [(x.name, r(sp.sympify(x.initial)), x.kind, x.element, x.unit) for x in s.states],
                     [(i[0], i[2], i[3]) for i in s.inputs], [(o[0], r(o[1])) for o in s.outputs], s.notes)
    with open(out, "wb") as fh:
        pickle.dump({"engine": str(Path(sys.modules["bondgraph"].__file__).parents[1]), "models": res}, fh)


def same_as(other: str) -> int:
    import os
    import pickle
    import subprocess
    import tempfile

    here = str(Path(__file__).resolve().parents[2])
    got = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, tree in enumerate((here, str(Path(other).resolve()))):
            out = os.path.join(tmp, f"{k}.pkl")
            env = dict(os.environ, PYTHONPATH=tree, PYTHONHASHSEED="0")
            p = subprocess.run([sys.executable, __file__, "--same-child", out], env=env, cwd=here,
                               capture_output=True, text=True)
            if p.returncode:
                raise SystemExit(f"deriving with {tree} failed:\n{p.stderr}")
            with open(out, "rb") as fh:
                d = pickle.load(fh)
            if not d["engine"].startswith(tree):
                raise SystemExit(f"the child imported bondgraph from {d['engine']}, not {tree}")
            got.append(d["models"])
    bad = 0
    for name in got[0]:
        a, b = got[0][name], got[1].get(name)
        same = a == b
        bad += not same
        what = "derives" if a[0] == "ok" else "error"
        print(f"{'same' if same else 'DIFFERENT':>9}  {name} ({what})")
    print(f"{len(got[0]) - bad} of {len(got[0])} models derive the same equations and programs")
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    ap.add_argument("--derivation", action="store_true", help="only the time to equations (issue 9)")
    ap.add_argument("--against", metavar="DIR", help="with --derivation: also time the engine of checkout DIR")
    ap.add_argument("--repeat", type=int, default=2, help="with --derivation: runs per case and engine")
    ap.add_argument("--same-as", metavar="DIR", help="compare the derived equations with those of checkout DIR")
    ap.add_argument("--derivation-child", nargs=2, metavar=("KIND", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--same-child", metavar="OUT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.same_child:
        return same_child(args.same_child)
    if args.same_as:
        raise SystemExit(same_as(args.same_as))
    if args.derivation_child:
        return derivation_child(args.derivation_child[0], int(args.derivation_child[1]))
    if args.derivation:
        return derivation(args.against, args.repeat)
    print(f"# machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}, "
          f"{time.strftime('%Y-%m-%d')}")

    sizes = [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1000] if not args.quick else [1, 4, 16, 32, 128]
    print("\n## RC ladder: time to equations and a 10 s simulation (BDF, numpy backend)")
    print(f"{'n':>6} {'equations [s]':>14} {'build+eqs [s]':>14} {'sim 10 s [s]':>13} {'program steps':>14}")
    teq = []
    for n in sizes:
        t_eq, system = to_equations(ladder, n)
        t_all = to_equations(ladder, n, with_build=True)[0]
        if n <= 256:
            t_eq = min(t_eq, to_equations(ladder, n)[0])
        teq.append(t_eq)
        if n <= 256 or not args.quick:
            t_sim, _ = timed(lambda: simulate(system, 10.0, backend="numpy",
                                              options=SolverOptions("BDF", 1e-6, 1e-9)))
        else:
            t_sim = float("nan")
        print(f"{n:>6} {t_eq:>14.4f} {t_all:>14.4f} {t_sim:>13.3f} {len(system.program):>14}")
    big = [i for i, n in enumerate(sizes) if n >= 32]
    print(f"growth exponent of time to equations (n >= 32): {slope([sizes[i] for i in big], [teq[i] for i in big]):.2f}")

    print("\n## Simple DC motor (BondGraphTools benchmark model): warm 10 s simulation")
    system = compile_model(simple_motor())
    for be in backends():
        simulate(system, 10.0, backend=be)
        t, res = timed(lambda: simulate(system, 10.0, backend=be), repeat=20)
        print(f"{be:>6}: {t * 1e3:.2f} ms  (LSODA, {res.info['nfev']} evaluations)")

    print("\n## Thesis DC motor (stiff shaft, rings at ~1.2 kHz): 1 s simulation")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from test_engine import dc_motor_model

    system = compile_model(dc_motor_model())
    for be in backends():
        simulate(system, 1.0, backend=be, inputs={"U": 12.0})
        t, res = timed(lambda: simulate(system, 1.0, backend=be, inputs={"U": 12.0}), repeat=5)
        print(f"{be:>6}: {t * 1e3:.2f} ms  (LSODA, {res.info['nfev']} evaluations)")

    Ns = [2, 4, 8, 16, 32] if not args.quick else [2, 4, 8]
    print("\n## Serial chain of N 3D rigid links: time to equations, one RHS evaluation")
    bes = backends()
    print(f"{'N':>4} {'equations [s]':>14} " + " ".join(f"{'rhs ' + b + ' [us]':>16}" for b in bes))
    tch = []
    for n in Ns:
        t_eq, system = to_equations(chain, n)
        tch.append(t_eq)
        costs = [rhs_cost(system, b) * 1e6 for b in bes]
        print(f"{n:>4} {t_eq:>14.3f} " + " ".join(f"{c:>16.1f}" for c in costs))
    print(f"growth exponent of time to equations: {slope(Ns, tch):.2f}")


if __name__ == "__main__":
    main()

"""3D mechanics benchmarks: prints tables; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_mechanics.py [--quick] [--repeat R] [--only SECTION ...]

Sections (``--only`` takes any of ``models``, ``scaling``, ``rhs``):

* ``models``: time to equations of ``robots/finger.bg``, ``robots/hand.bg`` and
  random serial chains built from the same ``.bg`` components
  (``library/mdh_chain.bg`` with the table of ``random_chain(n, seed)``) at
  n = 8, 16, 32.  Two figures per model: load + causality + equations, and
  causality + equations alone (on the loaded model).  Growth exponent over n.
* ``scaling``: serial chains of N 3D rigid links, N = 2 ... 64, built two ways
  (the Python API, ``bench_engine.chain``, and the ``.bg`` components);
  causality + equations; growth exponents (all N and N >= 8).  The engine
  target is growth <= N^1.3.
* ``rhs``: one right-hand-side evaluation of the finger,
  ``compile_backend(system, backend).derivatives(t, x, u, p)`` called from
  Python, per backend, and the Lagrange reference's ``forward_dynamics``;
  ratio to the issue's reference figure for pinocchio 4.1 (ABA of a 4-DOF
  chain, 1.6-2 us per call from Python; target for the C backend: within 2x).

Every time-to-equations figure starts from an empty sympy cache
(``sympy.core.cache.clear_cache()`` before the model is loaded or built): a
repeat of the same model would otherwise be served from the cache and look
several times faster than a first derivation.  The figure is the best of
``--repeat`` runs.  The machines are shared and noisy: compare ratios taken
in one run.
"""
from __future__ import annotations

import argparse
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bondgraph  # noqa: E402  (first: it sizes the sympy cache before sympy loads)
from sympy.core.cache import clear_cache  # noqa: E402
from bondgraph.causality import assign_causality  # noqa: E402
from bondgraph.equations import derive_equations  # noqa: E402
from bondgraph.lang.elaborate import elaborate  # noqa: E402
from bondgraph.reference import LagrangeModel, finger_model, random_chain  # noqa: E402
from bondgraph.simulate import compile_backend  # noqa: E402

from bench_engine import backends, chain, slope  # noqa: E402

ROBOTS = ROOT / "robots"

#: pinocchio 4.1, ABA of a 4-DOF chain, per call from Python (the issue's figure) [s]
PINOCCHIO_ABA = (1.6e-6, 2.0e-6)


# ------------------------------------------------------------------ models
def bg_chain_text(n: int) -> str:
    """A torque-driven n-joint MDHChain on a fixed base (robots/chain5.bg for any n)."""
    inputs = "\n".join(f"    input tau{i} [N*m] = 0" for i in range(1, n + 1))
    taus = ", ".join(f"tau{i}" for i in range(1, n + 1))
    return f"""import "../library/mdh_chain.bg"
model Chain{n} "{n} revolute joints and links from the table F" {{
    data F = "data/chain5.json"
{inputs}
    FixedBase base
    MDHChain chain(F = F)
    FreeEnd tip
    base.w -> chain.base_w
    base.v -> chain.base_v
    chain.tip_w -> tip.w
    chain.tip_v -> tip.v
    let taus = [{taus}]
    for i in 1..{n} {{
        Se act[i] = taus[i]
        act[i] -> chain.joint[i].drive
        output q[i] = chain.q[i]
    }}
}}
"""


def bg_chain(n: int, seed: int = 1):
    """The .bg chain of n links with the table of ``random_chain(n, seed)``."""
    # elaborated as if it were a file in robots/, so imports resolve the same way
    return elaborate(bg_chain_text(n), f"chain{n}.bg", ROBOTS / f"chain{n}.bg",
                     data={"F": random_chain(n, seed)})


def load_bg(path: Path):
    return lambda: bondgraph.load_model(path)


# ----------------------------------------------------------------- timing
def time_to_equations(build, repeat: int) -> tuple[float, float, object]:
    """Best (load + causality + equations, causality + equations) over ``repeat`` cold-cache runs."""
    best_total = best_eq = np.inf
    system = None
    for _ in range(repeat):
        system = None
        gc.collect()
        clear_cache()
        t0 = time.perf_counter()
        model = build()
        t1 = time.perf_counter()
        system = derive_equations(assign_causality(model))
        t2 = time.perf_counter()
        best_total = min(best_total, t2 - t0)
        best_eq = min(best_eq, t2 - t1)
    return best_total, best_eq, system


def per_call(f, args, calls: int, repeat: int) -> float:
    """Best mean time of one call of ``f(*args)`` over ``repeat`` batches of ``calls``."""
    f(*args)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            f(*args)
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def fmt_exp(ns, ts) -> str:
    return f"{slope(ns, ts):.2f}"


# ---------------------------------------------------------------- sections
def section_models(repeat: int, quick: bool) -> None:
    print("\n## Time to equations of the .bg models (cold sympy cache, best of "
          f"{repeat})")
    rows = [("robots/finger.bg", load_bg(ROBOTS / "finger.bg")),
            ("robots/hand.bg", load_bg(ROBOTS / "hand.bg"))]
    ns = [8, 16] if quick else [8, 16, 32]
    rows += [(f"bg chain n={n}", (lambda n=n: bg_chain(n))) for n in ns]
    print(f"| model | states | program steps | load + causality + equations [s] | causality + equations [s] |")
    print("| --- | --- | --- | --- | --- |")
    tot, eqs = [], []
    for name, build in rows:
        t_total, t_eq, system = time_to_equations(build, repeat)
        print(f"| {name} | {len(system.states)} | {len(system.program)} | {t_total:.3f} | {t_eq:.3f} |", flush=True)
        if name.startswith("bg chain"):
            tot.append(t_total)
            eqs.append(t_eq)
    print(f"growth exponent over n = {ns}: load + causality + equations {fmt_exp(ns, tot)}, "
          f"causality + equations {fmt_exp(ns, eqs)}")


def section_scaling(repeat: int, quick: bool) -> None:
    ns = [2, 4, 8, 16] if quick else [2, 4, 8, 16, 32, 64]
    print(f"\n## Serial chains of N 3D rigid links: causality + equations [s] (cold sympy cache, best of {repeat})")
    print("| N | Python API (bench_engine.chain) | .bg components (mdh_chain.bg) |")
    print("| --- | --- | --- |")
    api, bg = [], []
    for n in ns:
        r = repeat if n <= 32 else max(1, repeat - 1)
        api.append(time_to_equations(lambda: chain(n), r)[1])
        bg.append(time_to_equations(lambda: bg_chain(n), r)[1])
        print(f"| {n} | {api[-1]:.3f} | {bg[-1]:.3f} |", flush=True)
    big = [i for i, n in enumerate(ns) if n >= 8]
    print(f"growth exponent, all N: Python API {fmt_exp(ns, api)}, .bg {fmt_exp(ns, bg)}")
    print(f"growth exponent, N >= 8: Python API {fmt_exp([ns[i] for i in big], [api[i] for i in big])}, "
          f".bg {fmt_exp([ns[i] for i in big], [bg[i] for i in big])}")


def section_rhs(repeat: int, quick: bool) -> None:
    calls = 2000 if quick else 20000
    print(f"\n## One right-hand-side evaluation of the finger, from Python (best of {repeat} x {calls} calls)")
    system = derive_equations(assign_causality(bondgraph.load_model(ROBOTS / "finger.bg")))
    x = system.initial_state() + 0.1
    u = np.array([i[2] for i in system.inputs], dtype=float) + 1e-3
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    ref: LagrangeModel = finger_model()
    q, qd, tau = np.full(4, 0.1), np.full(4, 0.1), np.full(4, 1e-3)
    lo, hi = PINOCCHIO_ABA
    print("| evaluation | per call [us] | / pinocchio ABA (1.6-2 us) |")
    print("| --- | --- | --- |")
    costs = {}
    for be in backends():
        model = compile_backend(system, be)
        costs[be] = per_call(model.derivatives, (0.0, x, u, p), calls, repeat)
        if be == "c" and hasattr(model, "_der_fn"):
            # breakdown: the bare ctypes call of bg_derivatives on loaded buffers (no copies in or out)
            model.derivatives(0.0, x, u, p)
            costs["c: bare bg_derivatives ctypes call"] = per_call(
                model._der_fn, (0.0, model._xp, model._up, model._pp, model._dp, model._wp), calls, repeat)
    costs["Lagrange reference forward_dynamics"] = per_call(ref.forward_dynamics, (q, qd, tau),
                                                            max(calls // 10, 200), repeat)
    for name, c in costs.items():
        label = f"bondgraph {name} backend `derivatives`" if name in ("numpy", "c") else name
        print(f"| {label} | {c * 1e6:.2f} | {c / hi:.1f}-{c / lo:.1f}x |")
    if "c" in costs:
        c = costs["c"]
        verdict = ("met" if c <= 2 * lo else "met against 2 us, not against 1.6 us" if c <= 2 * hi else "not met")
        print(f"C backend target (within 2x of pinocchio: <= {2 * lo * 1e6:.1f}-{2 * hi * 1e6:.1f} us): "
              f"{verdict} ({c * 1e6:.2f} us)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer calls")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (the best is kept)")
    ap.add_argument("--only", nargs="+", choices=["models", "scaling", "rhs"], help="sections to run")
    args = ap.parse_args()
    print(f"# machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}, "
          f"{time.strftime('%Y-%m-%d')}")
    # warm the imports (parser, codegen) before timing anything
    derive_equations(assign_causality(bg_chain(2)))
    sections = args.only or ["models", "scaling", "rhs"]
    for name in sections:
        {"models": section_models, "scaling": section_scaling, "rhs": section_rhs}[name](args.repeat, args.quick)


if __name__ == "__main__":
    main()

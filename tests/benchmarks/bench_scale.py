"""Scale benchmark of issue 9: serial chains of N identical 3D links, equations to C to RHS.

Run:  python tests/benchmarks/bench_scale.py [--sizes 4 8 16 32 64] [--cap SECONDS]
                                             [--no-hand] [--batch B] [--build-max N] [--robot FILE.bg ...]

Every chain is N copies of one link (``random_chain(1, seed)``: full inertia
tensor from a random rotation, COM off the joint axis, MDH geometry with
alpha, a, d, theta_offset all non-zero), built with the Python API
(``bondgraph.mechanics.add_serial_chain``, the code path of
``bench_engine.chain``), torque-driven at every joint; ``--build-max N`` stops the chains above N
after the C is generated (time to equations and code size only).
``--robot FILE.bg`` adds any ``.bg`` model (the robots of the issue "The full
mobile manipulator" once they exist).  The 16-DOF ``robots/hand.bg`` (built from the library's
``hand.bg``/``finger.bg``/``mdh_chain.bg``) is added as the nearest thing to
the issue's 16-DOF upper body, which the library cannot build yet.

Each model runs in its own child process (fresh sympy cache, fresh and empty
``BONDGRAPH_CACHE_DIR`` so gcc always builds cold, its own rusage); the child
reports every stage as it finishes and the parent stops it when one stage
takes longer than ``--cap`` seconds (default 900).  Columns:

* equations: CPU time (``time.process_time``) of building the model,
  ``assign_causality`` and ``derive_equations``, after a warm-up on a 1-link
  chain (lazy imports) and with the sympy cache cleared.
* C lines: lines of ``generate_c(system, jacobian=False)``, the source the C
  backend compiles by default; the longest function in it; its translation
  units (more than one: split into chunk functions, compiled in parallel);
  generate: CPU time of ``generate_c`` (sympy printing).
* gcc: CPU time of the compiler processes (``RUSAGE_CHILDREN`` user + system)
  for compiling that source on an empty cache (what ``compile_c_model`` does
  after generating it), its wall time ("gcc wall"), and the optimisation
  flag; peak: ``ru_maxrss`` of the largest compiler process.  On Linux a forked child starts with its
  parent's resident size, so the peak is never below the benchmark
  process's own size at the fork (printed as the "fork floor"): a peak near
  that floor means gcc itself used less.
* RHS: ``CModel.derivatives(t, x, u, p)`` per call from Python (through the
  extension of :mod:`bondgraph.codegen.pycall`, built before timing, where it
  builds; the table's footer says which path was used); the bare
  ctypes call of ``bg_derivatives`` on loaded buffers (no copies); and per
  state inside one ``derivatives_batch`` call over about 2 ms worth of states
  (10 to ``--batch``).  Each
  is the best of 40 batches of about 2 ms, the batches of all figures
  (pinocchio's too) interleaved so that they see the same load.
* pinocchio: only when ``import pinocchio`` works.  The same link data as a
  pinocchio model (revolute-z joints placed by ``Rx(alpha) Tx(a)
  Rz(theta_offset) Tz(d)``, link inertia about the COM), first checked against
  the Lagrange reference's ``forward_dynamics`` (max relative error printed),
  then ``pin.aba(model, data, q, v, tau)`` timed per call from Python the same
  way; ratio = C RHS per call / ABA per call, in the same process.

Growth exponents are log-log least-squares slopes over the chains with N >= 8.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if __name__ == "__main__":
    # run as a script from a checkout; imported by tests (test_c_split), the installed
    # package, which a checkout on sys.path would shadow (tests/test_install.py)
    sys.path.insert(0, str(ROOT))

SEED = 4


# ------------------------------------------------------------------ models
def link_chain(n: int, seed: int = SEED) -> dict:
    """A model dictionary (finger.json schema) of n identical links."""
    from bondgraph.reference import random_chain

    one = random_chain(1, seed)["joints"][0]
    joints = []
    for i in range(n):
        j = dict(one, name=f"q{i + 1}", parent=i - 1)
        joints.append(j)
    tip = {"parent": n - 1, "alpha": one["alpha"], "a": one["a"], "d": one["d"], "theta_offset": 0.0}
    return {"name": f"identical_chain_{n}", "source": f"bench_scale: random_chain(1, {seed}) repeated",
            "gravity": [0.0, 0.0, -9.81], "joints": joints, "tip": tip}


def build_chain(n: int):
    from bondgraph.mechanics import add_serial_chain
    from bondgraph.model import Model

    m = Model(f"chain{n}")
    taus = [m.input(f"tau{i + 1}", 0.0) for i in range(n)]
    add_serial_chain(m, link_chain(n), torques=taus)
    return m


def build_hand():
    import bondgraph

    return bondgraph.load_model(ROOT / "robots" / "hand.bg")


def build_file(path: str):
    import bondgraph

    return bondgraph.load_model(Path(path))


# --------------------------------------------------------------- pinocchio
def pin_model(data: dict):
    import pinocchio as pin

    model = pin.Model()
    model.gravity.linear = np.asarray(data["gravity"], dtype=float)
    ids = [0]
    for j in data["joints"]:
        ca, sa = np.cos(j["alpha"]), np.sin(j["alpha"])
        ct, st = np.cos(j["theta_offset"]), np.sin(j["theta_offset"])
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        rz = np.array([[ct, -st, 0], [st, ct, 0], [0, 0, 1]])
        pos = np.array([j["a"], -j["d"] * sa, j["d"] * ca])
        placement = pin.SE3(rx @ rz, pos)
        jid = model.addJoint(ids[j["parent"] + 1], pin.JointModelRZ(), placement, j["name"])
        model.appendBodyToJoint(jid, pin.Inertia(j["mass"], np.asarray(j["com"], float),
                                                 np.asarray(j["inertia"], float)), pin.SE3.Identity())
        ids.append(jid)
    return model


def pin_check(data: dict, model) -> float:
    """Max relative difference of ABA and the Lagrange reference's forward dynamics at 3 random states."""
    import pinocchio as pin
    from bondgraph.reference import LagrangeModel

    ref = LagrangeModel.from_dict(data)
    pdata = model.createData()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(3):
        q, v, tau = (rng.uniform(-1, 1, model.nq) for _ in range(3))
        a = pin.aba(model, pdata, q, v, tau)
        r = ref.forward_dynamics(q, v, tau)
        worst = max(worst, float(np.abs(a - r).max() / np.abs(r).max()))
    return worst


# ----------------------------------------------------------------- child
def interleaved(cases: dict, target: float = 2e-3, repeat: int = 40) -> dict:
    """Best mean time per call of each ``f(*args)`` in ``cases``, batches of about ``target`` s.

    The batches of all cases alternate, so that every figure (and every ratio)
    sees the same load; short batches and the best of many let a figure come
    from a stretch where the process had a core to itself.
    """
    calls = {}
    for name, (f, args, per) in cases.items():
        f(*args)
        t0 = time.perf_counter()
        f(*args)
        calls[name] = max(1, int(target / max(time.perf_counter() - t0, 1e-9)))
    best = dict.fromkeys(cases, np.inf)
    for _ in range(repeat):
        for name, (f, args, per) in cases.items():
            k = calls[name]
            t0 = time.perf_counter()
            for _ in range(k):
                f(*args)
            best[name] = min(best[name], (time.perf_counter() - t0) / (k * per))
    return best


def emit(**kw) -> None:
    print(json.dumps(kw), flush=True)


def child(which: str, batch: int, build: bool = True) -> None:
    import bondgraph  # noqa: F401  (sizes the sympy cache before sympy loads)
    from bondgraph.causality import assign_causality
    from bondgraph.codegen import c as cgen
    from bondgraph.codegen.c import generate_c
    from bondgraph.equations import derive_equations

    from sympy.core.cache import clear_cache

    # warm the lazy imports on a 1-link chain, then start from an empty sympy cache
    derive_equations(assign_causality(build_chain(1)))
    clear_cache()
    gc.collect()
    n = int(which) if which.isdigit() else None
    c0, w0 = time.process_time(), time.perf_counter()
    model = build_chain(n) if n is not None else build_hand() if which == "hand" else build_file(which)
    system = derive_equations(assign_causality(model))
    emit(stage="equations", cpu=time.process_time() - c0, wall=time.perf_counter() - w0,
         states=len(system.states), steps=len(system.program))

    c0 = time.process_time()
    source = generate_c(system, jacobian=False)
    gen_cpu = time.process_time() - c0
    funcs = [f.count("\n") for f in source.split("\n}\n")]
    units = cgen.split_units(source)
    emit(stage="generate", lines=source.count("\n"), mbytes=len(source) / 1e6, longest=max(funcs),
         units=len(units), cpu=gen_cpu)

    if not build:
        return
    r0_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    # what compile_c_model does after generate_c (the source is not generated twice)
    n_statements = cgen._count_statements(system)
    so = cgen._compile(source, n_statements, None)
    cm = cgen.CModel(system, so, source, symbolic_jacobian_on_demand=cgen._want_symbolic_jacobian(system))
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cmd = cgen.compiler_command(n_statements, source.count("\n") if len(units) > 1 else None)
    emit(stage="gcc", cpu=(r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
         wall=time.perf_counter() - w0, peak_mb=r1.ru_maxrss / 1024.0, fork_floor_mb=r0_self / 1024.0,
         opt=next(f for f in cmd if f.startswith("-O")), jobs=cgen._jobs())

    rng = np.random.default_rng(1)
    x = system.initial_state() + rng.uniform(-0.3, 0.3, len(system.states))
    u = np.array([i[2] for i in system.inputs], dtype=float) + 1e-3
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    # the call path a long run ends on: the extension of bondgraph.codegen.pycall (built now, not
    # after pycall.BUILD_AFTER ctypes calls somewhere inside the timing batches), else ctypes
    from bondgraph.codegen import pycall

    if pycall.enabled() and cm._fast is None:
        cm._fast = pycall.caller_for(cm, build=True)
        if cm._fast is not None:
            cm._addr = pycall.addr_function()
        cm._fast_wanted = False
    call_path = "extension" if cm._fast is not None else "ctypes"
    cm.derivatives(0.0, x, u, p)  # loads the ctypes buffers for the bare call
    # about 2 ms per batch call (at most ``batch`` states), like the other timing batches
    t0 = time.perf_counter()
    for _ in range(20):
        cm._der_fn(0.0, cm._xp, cm._up, cm._pp, cm._dp, cm._wp)
    batch = int(min(batch, max(10, 2e-3 / ((time.perf_counter() - t0) / 20))))
    X = x + rng.uniform(-0.1, 0.1, (batch, len(x)))
    cases = {"one": (cm.derivatives, (0.0, x, u, p), 1),
             "bare": (cm._der_fn, (0.0, cm._xp, cm._up, cm._pp, cm._dp, cm._wp), 1),
             "batch": (cm.derivatives_batch, (0.0, X, u, p), batch)}
    try:
        import pinocchio as pin
    except ImportError:
        pin = None
    err = note = None
    if pin is not None and n is not None:
        data = link_chain(n)
        pm = pin_model(data)
        err = pin_check(data, pm)
        q, v, tau = (rng.uniform(-1, 1, n) for _ in range(3))
        cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau), 1)
    elif pin is not None and which.endswith(".bg"):
        # the same tree through `bondgraph export-urdf` (a planar root and free wheels for the
        # mobile robots: the no-slip constraint is not in a URDF, so pinocchio's system has
        # two more velocities; the cost of its ABA is what compares)
        try:
            from bondgraph.export.urdf import render_urdf, urdf_tree

            pm = pin.buildModelFromXML(render_urdf(urdf_tree(build_file(which))))  # a fresh model
            q = pin.integrate(pm, pin.neutral(pm), rng.uniform(-1, 1, pm.nv))
            v, tau = (rng.uniform(-1, 1, pm.nv) for _ in range(2))
            cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau), 1)
            note = f"pinocchio model from export-urdf: nq = {pm.nq}, nv = {pm.nv}"
        except Exception as exc:  # noqa: BLE001 (no pinocchio figure for this model, say why)
            note = f"no pinocchio model from its URDF: {type(exc).__name__}: {exc}"
            pin = None
    best = interleaved(cases)
    emit(stage="rhs", one=best["one"], bare=best["bare"], batch=best["batch"], batch_states=batch,
         call=call_path)
    if pin is not None and "aba" in best:
        emit(stage="pin", available=True, version=pin.__version__, aba=best["aba"], check=err, note=note)
    else:
        emit(stage="pin", available=False, note=note)


# ---------------------------------------------------------------- parent
def run_one(which: str, args) -> dict:
    """Run the child for one model; returns the stages it finished (and 'stopped' if capped)."""
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="bg-scale-cache-") as cache:
        env = dict(os.environ, BONDGRAPH_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        env.pop("BONDGRAPH_CACHE", None)
        cmd = [sys.executable, __file__, "--child", which, "--batch", str(args.batch)]
        if args.build_max is not None and which.isdigit() and int(which) > args.build_max:
            cmd.append("--no-build")
        # its own process group, so that a stop also ends the compiler it may be running
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
        stage_start = time.perf_counter()
        try:
            while True:
                left = args.cap - (time.perf_counter() - stage_start)
                ready, _, _ = select.select([proc.stdout], [], [], max(left, 0))
                if not ready:
                    out["stopped"] = f"a stage exceeded the cap of {args.cap:g} s"
                    os.killpg(proc.pid, signal.SIGKILL)
                    break
                line = proc.stdout.readline()
                if not line:
                    break
                rec = json.loads(line)
                out[rec.pop("stage")] = rec
                print(f"  [{which}] {time.strftime('%H:%M:%S')} {list(out)[-1]}: {rec}", file=sys.stderr, flush=True)
                stage_start = time.perf_counter()
        finally:
            proc.wait()
        if proc.returncode and "stopped" not in out:
            out["stopped"] = f"child exited with status {proc.returncode}"
    return out


def slope(ns, ts) -> float:
    return float(np.polyfit(np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float)), 1)[0])


def fmt(rec: dict | None, key: str, scale: float = 1.0, spec: str = ".2f") -> str:
    if not rec or key not in rec:
        return "-"
    return format(rec[key] * scale, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--robot", nargs="+", default=[], metavar="FILE.bg", help="also these .bg models")
    ap.add_argument("--no-hand", action="store_true", help="skip robots/hand.bg")
    ap.add_argument("--cap", type=float, default=900.0, help="seconds allowed per stage per model")
    ap.add_argument("--batch", type=int, default=1000, help="states per derivatives_batch call")
    ap.add_argument("--build-max", type=int, help="chains above this N stop after generating the C (no gcc)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--no-build", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.batch, not args.no_build)
        return

    sizes = sorted(set(args.sizes))
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, load average {os.getloadavg()}, python {sys.version.split()[0]}")
    models = [str(n) for n in sizes] + ([] if args.no_hand else ["hand"]) + [str(Path(r).resolve()) for r in args.robot]
    res = {}
    for which in models:
        print(f"running {which} ...", file=sys.stderr, flush=True)
        res[which] = run_one(which, args)

    print("\n| model | states | equations CPU [s] | C lines | longest function [lines] | units | generate CPU [s] "
          "| gcc CPU [s] | gcc wall [s] | flag | gcc peak [MB] | RHS one call [us] | bare C call [us] "
          "| RHS per state, batch [us] | pinocchio ABA [us] | RHS / ABA |")
    print("|" + " --- |" * 16)
    for which in models:
        r = res[which]
        eq, gen, gcc, rhs, pin = (r.get(k) for k in ("equations", "generate", "gcc", "rhs", "pin"))
        name = "robots/hand.bg (16 DOF)" if which == "hand" else f"chain N = {which}" if which.isdigit() \
            else Path(which).name
        ratio = f"{rhs['one'] / pin['aba']:.2f}" if rhs and pin and pin.get("available") else "-"
        print(f"| {name} | {eq['states'] if eq else '-'} | {fmt(eq, 'cpu')} | {fmt(gen, 'lines', 1, ',d')} "
              f"| {fmt(gen, 'longest', 1, ',d')} | {fmt(gen, 'units', 1, 'd')} | {fmt(gen, 'cpu', 1, '.1f')} "
              f"| {fmt(gcc, 'cpu', 1, '.1f')} | {fmt(gcc, 'wall', 1, '.1f')} | {gcc['opt'] if gcc else '-'} "
              f"| {fmt(gcc, 'peak_mb', 1, '.0f')} "
              f"| {fmt(rhs, 'one', 1e6)} | {fmt(rhs, 'bare', 1e6)} | {fmt(rhs, 'batch', 1e6)} | {fmt(pin, 'aba', 1e6)} | {ratio} |")
        if "stopped" in r:
            print(f"|   ({name}: stopped: {r['stopped']}) |" + " |" * 15)
    paths = sorted({r["rhs"].get("call", "ctypes") for r in res.values() if "rhs" in r})
    if paths:
        print(f"RHS one call through: {', '.join(paths)} (the extension of bondgraph.codegen.pycall, else ctypes)")
    floors = [r["gcc"]["fork_floor_mb"] for r in res.values() if "gcc" in r]
    if floors:
        print(f"gcc peak floor (the benchmark process's own resident size at the fork): "
              f"{min(floors):.0f}-{max(floors):.0f} MB")
    for which in models:
        pin = res[which].get("pin")
        if pin and pin.get("available") and pin.get("check") is not None:
            print(f"pinocchio {pin['version']} model of chain N = {which} vs the Lagrange reference: "
                  f"max relative difference {pin['check']:.1e}")
        if pin and pin.get("note"):
            print(f"{which}: {pin['note']}")
    def col(ns, stage, key):
        return [res[str(n)][stage][key] for n in ns]

    gen = [n for n in sizes if n >= 8 and "generate" in res[str(n)]]
    if len(gen) >= 2:
        print(f"\ngrowth exponents over N = {gen}: equations CPU {slope(gen, col(gen, 'equations', 'cpu')):.2f}, "
              f"C lines {slope(gen, col(gen, 'generate', 'lines')):.2f}")
    chains = [n for n in sizes if n >= 8 and all(k in res[str(n)] for k in ("gcc", "rhs"))]
    if len(chains) >= 2:
        print(f"growth exponents over N = {chains}: gcc CPU {slope(chains, col(chains, 'gcc', 'cpu')):.2f}, "
              f"gcc peak {slope(chains, col(chains, 'gcc', 'peak_mb')):.2f}, "
              f"RHS one call {slope(chains, col(chains, 'rhs', 'one')):.2f}, "
              f"bare C call {slope(chains, col(chains, 'rhs', 'bare')):.2f}, "
              f"RHS per state in a batch {slope(chains, col(chains, 'rhs', 'batch')):.2f}")
        pins = [n for n in chains if res[str(n)].get("pin", {}).get("available")]
        if len(pins) >= 2:
            print(f"pinocchio ABA growth over N = {pins}: {slope(pins, col(pins, 'pin', 'aba')):.2f}")
    print(f"# finished {time.strftime('%H:%M:%S')}, load average {os.getloadavg()}")


if __name__ == "__main__":
    main()

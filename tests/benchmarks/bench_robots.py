"""The robots of issue 10: equations, C build, RHS cost; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_robots.py [--robots NAME ...] [--no-c NAME ...] [--cap SECONDS]

For each robot file of ``robots/`` (default: upper_body, mobile_manipulator,
mobile_manipulator_motors, mobile_manipulator_hands, assistant) a fresh child
process (fresh sympy cache, an empty ``BONDGRAPH_CACHE_DIR``, so gcc builds
cold) reports, as each stage finishes:

* equations: ``load_model`` + ``compile_model`` (parse, elaborate, causality,
  equations), CPU (``time.process_time``) and wall time; states, generalised
  velocities (the size of the mass-matrix block), program statements;
* numpy: generation of the NumPy program (``compile_backend(system, "numpy")``),
  CPU;
* C: ``generate_c(system, jacobian=False)`` lines and MB (the source the C
  backend compiles by default), then ``compile_backend(system, "c")`` on the
  empty cache: wall time and CPU of this process plus the compiler processes
  (``RUSAGE_CHILDREN``), and the peak resident size of the largest compiler
  process (``ru_maxrss``; on Linux never below this process's own size at the
  fork, printed as ``fork floor``);
* RHS: ``derivatives(t, x, u, p)`` per call from Python at a random state with
  random inputs, NumPy and C, best of 5 batches of about 0.2 s.

The parent prints a Markdown table, the machine and the load average before
and after.  A stage longer than ``--cap`` seconds (default 1800) stops that
robot.  These are measurements, not tests: the machine is shared and noisy.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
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
sys.path.insert(0, str(ROOT))

ROBOTS = ["upper_body", "mobile_manipulator", "mobile_manipulator_motors", "mobile_manipulator_hands",
          "assistant"]


def emit(**kw) -> None:
    print(json.dumps(kw), flush=True)


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def per_call(fn, args, batches: int = 5, seconds: float = 0.2) -> float:
    """Best per-call time [s] over ``batches`` batches of about ``seconds`` each."""
    fn(*args)
    t0 = time.perf_counter()
    fn(*args)
    one = max(time.perf_counter() - t0, 1e-7)
    k = max(1, int(seconds / one))
    best = np.inf
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(k):
            fn(*args)
        best = min(best, (time.perf_counter() - t0) / k)
    return best


def child(name: str, build_c: bool) -> None:
    import bondgraph  # noqa: F401  (sizes the sympy cache before sympy loads)
    from bondgraph import compile_model, load_model
    from bondgraph.codegen.c import generate_c
    from bondgraph.simulate import compile_backend

    from sympy.core.cache import clear_cache

    # lazy imports and the parser tables first, on a small model
    compile_model(load_model(ROOT / "robots" / "dc_motor.bg"))
    clear_cache()
    c0, w0 = time.process_time(), time.perf_counter()
    system = compile_model(load_model(ROOT / "robots" / f"{name}.bg"))
    emit(stage="equations", cpu=time.process_time() - c0, wall=time.perf_counter() - w0,
         states=len(system.state_names), steps=len(system.program), inputs=len(system.inputs))

    rng = np.random.default_rng(1)
    x = system.initial_state() + rng.uniform(-0.3, 0.3, len(system.state_names))
    u = rng.uniform(-0.1, 0.1, len(system.inputs))
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)

    c0 = time.process_time()
    npm = compile_backend(system, "numpy")
    gen_cpu = time.process_time() - c0
    emit(stage="numpy", gen_cpu=gen_cpu, rhs=per_call(npm.derivatives, (0.0, x, u, p)))

    if not build_c:
        return
    source = generate_c(system, jacobian=False)
    emit(stage="csource", lines=source.count("\n"), mbytes=len(source) / 1e6)
    floor = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    c0, k0, w0 = time.process_time(), _children_cpu(), time.perf_counter()
    cm = compile_backend(system, "c")
    emit(stage="c", wall=time.perf_counter() - w0, cpu=time.process_time() - c0,
         gcc_cpu=_children_cpu() - k0,
         peak_mb=resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, fork_floor_mb=floor)
    emit(stage="crhs", rhs=per_call(cm.derivatives, (0.0, x, u, p)),
         agree=float(np.abs(cm.derivatives(0.0, x, u, p) - npm.derivatives(0.0, x, u, p)).max()))


def run_one(name: str, build_c: bool, cap: float) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="bg-robots-cache-") as cache:
        env = dict(os.environ, BONDGRAPH_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        env.pop("BONDGRAPH_CACHE", None)
        cmd = [sys.executable, __file__, "--child", name] + ([] if build_c else ["--no-c", name])
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
        start = time.perf_counter()
        try:
            while True:
                left = cap - (time.perf_counter() - start)
                ready, _, _ = select.select([proc.stdout], [], [], max(left, 0))
                if not ready:
                    out["stopped"] = f"a stage exceeded the cap of {cap:g} s"
                    os.killpg(proc.pid, signal.SIGKILL)
                    break
                line = proc.stdout.readline()
                if not line:
                    break
                rec = json.loads(line)
                out[rec.pop("stage")] = rec
                print(f"  {name}: {line.strip()}", file=sys.stderr, flush=True)
                start = time.perf_counter()
        finally:
            proc.wait()
    return out


def _f(d: dict, stage: str, key: str, fmt: str, scale: float = 1.0) -> str:
    if stage not in d or key not in d[stage]:
        return "-"
    v = d[stage][key]
    return format(v if scale == 1.0 else v * scale, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="*", default=ROBOTS)
    ap.add_argument("--no-c", nargs="*", default=[], help="robots whose C backend is not built")
    ap.add_argument("--cap", type=float, default=1800.0)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.child not in args.no_c)
        return
    print(f"machine: {platform.machine()}, {platform.processor() or platform.platform()}, "
          f"{os.cpu_count()} CPUs; Python {platform.python_version()}")
    print(f"date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"load average {' / '.join(f'{v:.1f}' for v in os.getloadavg())}")
    rows = {name: run_one(name, name not in args.no_c, args.cap) for name in args.robots}
    print(f"end: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"load average {' / '.join(f'{v:.1f}' for v in os.getloadavg())}")
    print()
    print("| robot | states | inputs | program statements | equations CPU [s] (wall) | NumPy generation CPU [s] "
          "| C lines (MB) | C build wall [s] | C build CPU, gcc + Python [s] | gcc peak [MB] "
          "| RHS NumPy [us] | RHS C [us] |")
    print("| --- " * 12 + "|")
    for name, d in rows.items():
        eq = f"{_f(d, 'equations', 'cpu', '.1f')} ({_f(d, 'equations', 'wall', '.1f')})"
        cl = f"{_f(d, 'csource', 'lines', ',.0f')} ({_f(d, 'csource', 'mbytes', '.1f')})"
        cc = f"{_f(d, 'c', 'gcc_cpu', '.1f')} + {_f(d, 'c', 'cpu', '.1f')}"
        print(f"| {name} | {_f(d, 'equations', 'states', 'd')} | {_f(d, 'equations', 'inputs', 'd')} "
              f"| {_f(d, 'equations', 'steps', ',d')} | {eq} | {_f(d, 'numpy', 'gen_cpu', '.1f')} | {cl} "
              f"| {_f(d, 'c', 'wall', '.1f')} | {cc} | {_f(d, 'c', 'peak_mb', '.0f')} "
              f"| {_f(d, 'numpy', 'rhs', '.0f', 1e6)} | {_f(d, 'crhs', 'rhs', '.1f', 1e6)} |"
              + (f" stopped: {d['stopped']}" if "stopped" in d else ""))


if __name__ == "__main__":
    main()

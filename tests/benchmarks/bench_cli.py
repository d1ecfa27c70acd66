"""Cold start of the command line: prints a table; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_cli.py [--repeat N] [--model FILE]

Each command runs in a fresh subprocess (``python -m bondgraph ...``), so the
wall time is end to end: interpreter start-up, imports, parsing, causality,
equations, code generation and, for ``simulate``, the simulation itself.
The model is small (default ``robots/dc_motor.bg``), so the figures measure
the fixed cost a user pays on every call.  Target: at most 2 s each.

* ``--help``: argparse only, but ``python -m bondgraph`` imports the package.
* ``check``: parse, elaborate, causality, equations and the summary.
* ``simulate --stop 0.1 --backend numpy``: the above plus code generation,
  scipy's ``solve_ivp`` and printing the final values.

Set ``BONDGRAPH_CACHE_DIR=`` (empty) to measure without the parser-table cache.

One warm-up run per command comes first (bytecode and the parser cache are
written on first use, as after an install), then ``--repeat`` timed runs;
best and median of the wall time and of the child's CPU time (user + system,
less sensitive to a loaded machine) are reported.  These are measurements, not tests: the
machines are shared and noisy.
"""
from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TARGET = 2.0  # seconds


def commands(model: Path) -> list[tuple[str, list[str]]]:
    return [
        ("--help", ["--help"]),
        ("check", ["check", str(model)]),
        ("simulate", ["simulate", str(model), "--stop", "0.1", "--backend", "numpy"]),
    ]


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(args: list[str], env: dict) -> tuple[float, float]:
    """(wall, CPU) seconds of one ``python -m bondgraph ARGS`` in a fresh subprocess."""
    c0, t0 = _child_cpu(), time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "bondgraph", *args], capture_output=True, text=True,
                          env=env, cwd=REPO)
    dt, dc = time.perf_counter() - t0, _child_cpu() - c0
    if proc.returncode != 0:
        raise SystemExit(f"bondgraph {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return dt, dc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per command (default 5)")
    ap.add_argument("--model", type=Path, default=REPO / "robots" / "dc_motor.bg",
                    help="the small model (default robots/dc_motor.bg)")
    args = ap.parse_args(argv)

    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MPLBACKEND"] = "Agg"
    env.pop("BONDGRAPH_DEBUG", None)

    print(f"python {platform.python_version()} on {platform.machine()}, {os.cpu_count()} CPUs; "
          f"model {args.model.relative_to(REPO) if args.model.is_relative_to(REPO) else args.model}; "
          f"best and median of {args.repeat} fresh subprocesses after one warm-up; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'command':<10} {'wall best':>10} {'wall median':>12} {'CPU best':>9} {'CPU median':>11}"
          f"   [s], target <= {TARGET:g} s (best wall)")
    worst = 0.0
    for label, cmd in commands(args.model):
        run_once(cmd, env)  # warm-up: .pyc files and the parser cache
        runs = [run_once(cmd, env) for _ in range(args.repeat)]
        wall, cpu = [r[0] for r in runs], [r[1] for r in runs]
        worst = max(worst, min(wall))
        print(f"{label:<10} {min(wall):>10.3f} {statistics.median(wall):>12.3f} {min(cpu):>9.3f} "
              f"{statistics.median(cpu):>11.3f}   {'ok' if min(wall) <= TARGET else 'OVER'}")
    return 0 if worst <= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())

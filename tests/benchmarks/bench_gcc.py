"""gcc's CPU time on the generated C, per flag set and chunk size (issue 9), and the RHS it gives.

Run:  python tests/benchmarks/bench_gcc.py MODEL [--flags="-O1, -O2 -fno-tree-pre, ..."]
                                               [--chunks 400 800 ...] [--units 8000 ...]
                                               [--no-rhs] [--report]

MODEL is a chain size (``16``: the chain of ``bench_scale.py``) or a ``.bg``
file.  The model is derived once; for each chunk size (``CHUNK_LINES``) and
unit size (``UNIT_LINES``) the source of ``generate_c(system, jacobian=False)``
is generated again and split into its translation units; for each flag set
every unit is compiled with ``-c`` one after the other (so the CPU times do
not compete with each other) with the flags of
:func:`bondgraph.codegen.c.compiler_command` except the optimisation ones,
replaced by the set under test; the units are then linked.  Columns:

* gcc CPU: user + system time of the compiler processes (``RUSAGE_CHILDREN``),
  all units; "longest unit": the biggest one of them (the wall time of a
  parallel build with enough cores); peak: the largest ``ru_maxrss``;
* RHS: the bare ctypes call of ``bg_derivatives`` on loaded buffers, best of
  40 batches of about 2 ms, the batches of all the libraries interleaved so
  that they see the same load;
* max |diff|: the largest relative difference of ``bg_derivatives`` at 20
  random states from the first library built (0: bit-identical).

``--flags`` takes the flag sets separated by commas (write ``--flags=...``:
they start with a dash); ``default`` stands for today's choice (:func:`compiler_command`).
``--report PASSES`` adds ``-ftime-report`` to the first flag set and prints
the PASSES most expensive passes of the biggest unit.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import re
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))


def build_system(which: str):
    from bench_scale import build_chain, build_file
    from bondgraph.causality import assign_causality
    from bondgraph.equations import derive_equations

    model = build_chain(int(which)) if which.isdigit() else build_file(which)
    return derive_equations(assign_causality(model))


def _cpu() -> tuple[float, float]:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime, r.ru_maxrss / 1024.0


def compile_units(units: list[str], base: list[str], flags: list[str], folder: Path,
                  report: bool = False) -> dict:
    """Compile ``units`` one by one and link them; CPU per unit, peak, the library (and -ftime-report)."""
    folder.mkdir(parents=True, exist_ok=True)
    objects, per, peak, reports = [], [], 0.0, []
    for k, text in enumerate(units):
        src = folder / f"u{k}.c"
        src.write_text(text, encoding="utf-8")
        obj = src.with_suffix(".o")
        extra = ["-ftime-report"] if report else []
        c0, _ = _cpu()
        proc = subprocess.run(base + flags + extra + ["-c", "-o", str(obj), str(src)], capture_output=True,
                              text=True)
        c1, rss = _cpu()
        if proc.returncode:
            raise SystemExit(f"{shlex.join(flags)}: gcc failed:\n{proc.stderr[-3000:]}")
        per.append(c1 - c0)
        peak = max(peak, rss)
        reports.append(proc.stderr)
        objects.append(str(obj))
    so = folder / "model.so"
    proc = subprocess.run(base + flags + ["-o", str(so)] + objects + ["-lm"], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"link failed:\n{proc.stderr[-3000:]}")
    return {"cpu": sum(per), "longest": max(per), "peak": peak, "so": so,
            "report": reports[int(np.argmax(per))] if report else ""}


def passes(report: str, top: int) -> list[tuple[float, str]]:
    """The ``top`` passes of a ``-ftime-report`` with the most user time."""
    rows = []
    for line in report.splitlines():
        m = re.match(r"\s*(.+?)\s*:\s*([0-9.]+)\s*\(", line)
        if m and not m.group(1).startswith(("phase", "TOTAL")):
            rows.append((float(m.group(2)), m.group(1)))
    return sorted(rows, reverse=True)[:top]


def rhs_times(libs: dict, system, states: np.ndarray, u, p) -> dict:
    """Best time per bare call of each library's ``bg_derivatives``, batches interleaved."""
    from bondgraph.codegen.c import CModel

    cases = {}
    for key, so in libs.items():
        cm = CModel(system, so, "")
        cm.derivatives(0.0, states[0], u, p)
        cases[key] = (cm, (0.0, cm._xp, cm._up, cm._pp, cm._dp, cm._wp))
    calls = {}
    for key, (cm, args) in cases.items():
        t0 = time.perf_counter()
        for _ in range(20):
            cm._der_fn(*args)
        calls[key] = max(1, int(2e-3 / max((time.perf_counter() - t0) / 20, 1e-9)))
    best = dict.fromkeys(cases, np.inf)
    for _ in range(40):
        for key, (cm, args) in cases.items():
            k, f = calls[key], cm._der_fn
            t0 = time.perf_counter()
            for _ in range(k):
                f(*args)
            best[key] = min(best[key], (time.perf_counter() - t0) / k)
    values = {key: np.array([cm.derivatives(0.0, x, u, p) for x in states]) for key, (cm, _) in cases.items()}
    return best, values


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="chain size N or a .bg file")
    ap.add_argument("--flags", default="default", help="optimisation flag sets separated by commas")
    ap.add_argument("--chunks", type=int, nargs="+", default=[0], help="CHUNK_LINES values (0: today's)")
    ap.add_argument("--units", type=int, nargs="+", default=[0], help="UNIT_LINES values (0: today's)")
    ap.add_argument("--no-rhs", action="store_true", help="only compile")
    ap.add_argument("--report", type=int, default=0, metavar="PASSES",
                    help="-ftime-report of the first flag set's biggest unit: its PASSES costliest passes")
    args = ap.parse_args()

    from bondgraph.codegen import c as cgen

    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S %Z')}, load average {os.getloadavg()}, "
          f"{subprocess.run([cgen.CC, '--version'], capture_output=True, text=True).stdout.splitlines()[0]}")
    t0 = time.process_time()
    system = build_system(args.model)
    print(f"# {args.model}: {len(system.states)} states, equations {time.process_time() - t0:.1f} s CPU")
    default = cgen.compiler_command(0, 10 ** 9)
    base = [f for f in default if not (f.startswith("-O") or f.startswith("-f") and f != "-fPIC")]
    rng = np.random.default_rng(1)
    x0 = system.initial_state()
    states = x0 + rng.uniform(-0.3, 0.3, (20, len(x0)))
    u = np.array([i[2] for i in system.inputs], dtype=float) + 1e-3
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)

    rows, libs = [], {}
    chunk0, unit0 = cgen.CHUNK_LINES, cgen.UNIT_LINES
    with tempfile.TemporaryDirectory(prefix="bg-gcc-") as tmp:
        for chunk in args.chunks:
            for unit in args.units:
                cgen.CHUNK_LINES, cgen.UNIT_LINES = chunk or chunk0, unit or unit0
                c0 = time.process_time()
                source = cgen.generate_c(system, jacobian=False)
                gen = time.process_time() - c0
                units = cgen.split_units(source)
                lines = source.count("\n")
                for fs in [f.strip() for f in args.flags.split(",")]:
                    flags = shlex.split(fs)
                    if fs == "default":
                        cmd = cgen.compiler_command(cgen._count_statements(system),
                                                    lines if len(units) > 1 else None)
                        flags = [f for f in cmd if f not in base]
                    key = (cgen.CHUNK_LINES, cgen.UNIT_LINES, " ".join(flags))
                    r = compile_units(units, base, flags, Path(tmp) / str(len(rows)),
                                      report=bool(args.report) and not rows)
                    if r["report"]:
                        print(f"# -ftime-report, {key}, biggest unit:")
                        for sec, name in passes(r["report"], args.report):
                            print(f"#   {sec:6.2f} s  {name}")
                    rows.append(dict(key=key, lines=lines, units=len(units), gen=gen, **r))
                    libs[key] = r["so"]
                    print(f"  {key}: gcc {r['cpu']:.2f} s CPU", file=sys.stderr, flush=True)
        best, values = ({}, {}) if args.no_rhs else rhs_times(libs, system, states, u, p)
    first = values.get(rows[0]["key"]) if values else None
    print("\n| CHUNK_LINES | UNIT_LINES | flags | C lines | units | generate CPU [s] | gcc CPU [s] "
          "| longest unit [s] | gcc peak [MB] | RHS bare call [us] | max rel diff |")
    print("|" + " --- |" * 11)
    for r in rows:
        k = r["key"]
        rhs = f"{best[k] * 1e6:.2f}" if best else "-"
        diff = "-"
        if first is not None:
            scale = np.maximum(np.abs(first), 1e-300)
            diff = f"{float(np.max(np.abs(values[k] - first) / scale)):.1e}"
        print(f"| {k[0]} | {k[1]} | `{k[2]}` | {r['lines']:,d} | {r['units']} | {r['gen']:.1f} | {r['cpu']:.2f} "
              f"| {r['longest']:.2f} | {r['peak']:.0f} | {rhs} | {diff} |")
    print(f"# finished {time.strftime('%H:%M:%S')}, load average {os.getloadavg()}")


if __name__ == "__main__":
    main()

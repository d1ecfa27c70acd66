"""FMU export benchmarks: prints a table; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_fmu.py [--repeat N]

* Export time of the DC motor and the finger: ``export_fmu`` from an
  equation system to the ``.fmu`` (description, C generation, gcc -O2,
  loading the binary to check it, zipping), best of N.
* Simulation speed with FMPy, in simulated seconds per wall-clock second:
  Model Exchange (FMPy's CVode, rtol 1e-6) and Co-Simulation (the embedded
  Dormand-Prince 5(4) and RODAS4 at rtol 1e-6, atol 1e-9), output every 1 ms.
  The DC motor gets U = 12 V for 1 s; the finger gets constant joint torques
  (2, 1, 0.5, 0.2 mN m) from rest for 0.2 s.  The wall time includes FMPy's
  extraction and instantiation (about 10 ms), as an importer sees it.

These are measurements, not tests: the machines are shared and noisy.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from fmpy import simulate_fmu  # noqa: E402

from bondgraph.equations import compile_model  # noqa: E402
from bondgraph.export import export_fmu  # noqa: E402
from bondgraph.mechanics import add_serial_chain  # noqa: E402
from bondgraph.model import Model  # noqa: E402
from test_engine import dc_motor_model  # noqa: E402

TORQUES = (2e-3, 1e-3, 5e-4, 2e-4)


def finger_model() -> Model:
    m = Model("finger")
    chain = json.loads((REPO / "library" / "data" / "finger.json").read_text(encoding="utf-8"))
    add_serial_chain(m, chain, torques=[m.input(f"tau{i + 1}") for i in range(4)])
    return m


def inputs(names, values, stop):
    dtype = [("time", float)] + [(n, float) for n in names]
    return np.array([(0.0, *values), (stop, *values)], dtype=dtype)


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure, best kept (default 3)")
    args = ap.parse_args()
    print(f"# bondgraph FMU benchmarks, {time.strftime('%Y-%m-%d')}, {platform.platform()}, "
          f"{platform.processor() or platform.machine()}, Python {platform.python_version()}")
    cases = [
        ("dc_motor", compile_model(dc_motor_model()), ["U"], [12.0], 1.0),
        ("finger", compile_model(finger_model()), [f"tau{i + 1}" for i in range(4)], list(TORQUES), 0.2),
    ]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, system, in_names, in_values, stop in cases:
            path = Path(tmp) / f"{name}.fmu"
            export_s, _ = best(lambda: export_fmu(system, path, overwrite=True), args.repeat)
            table = inputs(in_names, in_values, stop)
            common = dict(stop_time=stop, output_interval=1e-3, input=table, output=system.output_names)
            speeds = {}
            for label, kw in (("ME (CVode)", dict(fmi_type="ModelExchange", relative_tolerance=1e-6)),
                              ("CS DOPRI5", dict(fmi_type="CoSimulation",
                                                 start_values={"_solver": 0, "_rtol": 1e-6, "_atol": 1e-9})),
                              ("CS RODAS4", dict(fmi_type="CoSimulation",
                                                 start_values={"_solver": 1, "_rtol": 1e-6, "_atol": 1e-9}))):
                wall, _ = best(lambda: simulate_fmu(str(path), **common, **kw), args.repeat)
                speeds[label] = stop / wall
            rows.append((name, len(system.states), export_s, speeds))
    labels = list(rows[0][3])
    print()
    print("| model | states | export (s) | " + " | ".join(f"{k} (sim s / wall s)" for k in labels) + " |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in labels) + " |")
    for name, nx, export_s, speeds in rows:
        print(f"| {name} | {nx} | {export_s:.2f} | " + " | ".join(f"{speeds[k]:.3g}" for k in labels) + " |")


if __name__ == "__main__":
    main()

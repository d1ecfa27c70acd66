"""Stiffness of the robots under joint control, and the FMU's stiff Co-Simulation solver (issue 9).

Run:  python tests/benchmarks/bench_stiff.py [--only assistant_pd ...] [--fmu-dir DIR] [--stop S]
             [--settings bdf dop853 ...] [--record q all] [--eig] [--repeat N]

* ``--eig``: the spectrum of df/dx (forward differences on the C backend)
  at points of a reference run (t = 0, 0.5, 1, 1.5, 3 s): the eigenvalues of
  largest modulus, the modes' largest components (state names), and the step
  |h lambda| = 6.4 at which DOP853's stability region ends on the negative
  real axis: what bounds the explicit method's step.
* Co-Simulation runs through ``fmpy.simulate_fmu`` (FMPy's defaults: 1000
  communication steps over 5 s, the DefaultExperiment tolerance 1e-8) for
  each solver setting of bench_fmu.SETTINGS, recording either the joint
  angles only (``--record q``: the ``q_*`` outputs) or every output
  (``all``: 822 outputs of the 56-DOF robot; FMPy's per-step ``getReal``
  of all of them and its recording cost ~0.5 ms per step in Python, about
  0.5 s CPU per run: more than the solver).  Real-time factor in CPU time
  of this process (``time.process_time``; best of ``--repeat``), the
  solver's statistics, and the errors against the C backend's ``simulate``
  (DOP853, rtol 1e-10, atol 1e-12): the largest difference of the joint
  angles over the run and the distance of the final pose from q_goal.

Without ``--fmu-dir`` each robot is exported first with the object cache of
BONDGRAPH_CACHE_DIR (slow the first time).  Measurements, not tests.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "benchmarks"))

import bench_fmu  # noqa: E402  (SETTINGS, check_ctl, q_goal_of)
#: DOP853's stability interval on the negative real axis: |R(z)| = 1 at z = -6.39 (its 12-stage tableau)
DOP853_REAL_STABILITY = 6.4


def spectrum(name: str, times=(0.0, 0.5, 1.0, 1.5, 3.0)) -> None:
    """Print the stiff eigenvalues of df/dx along a reference run of robots/<name>.bg."""
    from bondgraph.equations import compile_model
    from bondgraph.lang import load_model
    from bondgraph.simulate import SolverOptions, compile_backend, simulate

    system = compile_model(load_model(REPO / "robots" / f"{name}.bg"))
    model = compile_backend(system, "c")
    pv = system.parameter_values()
    p = np.array([pv[n] for n in system.parameter_names])
    u = np.zeros(len(system.input_names))
    ref = simulate(system, max(times) + 1e-9, times=list(times), backend="c",
                   options=SolverOptions(method="DOP853", rtol=1e-10, atol=1e-12))
    names = system.state_names
    for k, t in enumerate(times):
        x = ref.states[:, k] if ref.states.shape[0] == len(names) else ref.states[k]
        f0 = model.derivatives(t, x, u, p)
        J = np.empty((len(x), len(x)))
        for j in range(len(x)):
            h = 1e-7 * (1.0 + abs(x[j]))
            xx = x.copy()
            xx[j] += h
            J[:, j] = (model.derivatives(t, xx, u, p) - f0) / h
        w, V = np.linalg.eig(J)
        order = np.argsort(-np.abs(w))
        lead = w[order[0]]
        print(f"t = {t:g} s: {len(x)} states, max Re {w.real.max():.2g}; largest |lambda|: "
              + ", ".join(f"{w[i].real:.0f}{w[i].imag:+.0f}i" for i in order[:6])
              + f"; DOP853 stable step <= {DOP853_REAL_STABILITY / abs(lead) * 1e3:.2f} ms")
        for i in order[:2]:
            v = np.abs(V[:, i])
            top = np.argsort(-v)[:3]
            print(f"    mode {w[i].real:.0f}: " + ", ".join(f"{names[j]} {v[j]:.2f}" for j in top))


def run(unzip: str, md, outputs, start_values: dict, stop: float):
    """(CPU s, solver statistics, result) of one fmpy Co-Simulation run of the extracted FMU."""
    from fmpy import instantiate_fmu, simulate_fmu

    messages: list[str] = []

    def logger(_env, _name, _status, _category, message):
        messages.append(message.decode() if isinstance(message, bytes) else str(message))

    c0 = time.process_time()
    fmu = instantiate_fmu(unzip, md, fmi_type="CoSimulation", logger=logger)
    res = simulate_fmu(unzip, fmi_type="CoSimulation", stop_time=stop, output=outputs,
                       start_values=start_values, fmu_instance=fmu, model_description=md, terminate=False)
    fmu.setDebugLogging(True, ["logCalls"])
    fmu.terminate()
    fmu.freeInstance()
    cpu = time.process_time() - c0
    stats = next((m.split(": ", 1)[1] for m in reversed(messages) if "accepted steps" in m), "")
    return cpu, stats, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=["assistant_pd"], help="robots (default assistant_pd)")
    ap.add_argument("--fmu-dir", help="use <dir>/<robot>.fmu, do not export")
    ap.add_argument("--stop", type=float, default=5.0, help="run [s] (5)")
    ap.add_argument("--settings", nargs="*", default=["bdf", "dop853"], choices=sorted(bench_fmu.SETTINGS))
    ap.add_argument("--record", nargs="*", default=["q", "all"], choices=["q", "all"])
    ap.add_argument("--repeat", type=int, default=2, help="runs per figure, best kept (2)")
    ap.add_argument("--eig", action="store_true", help="print the stiff eigenvalues first")
    ap.add_argument("--no-check", action="store_true", help="no C-backend reference run")
    args = ap.parse_args()

    from fmpy import extract, read_model_description

    print(f"# bench_stiff, {time.strftime('%Y-%m-%d %H:%M')} UTC, {platform.platform()}, "
          f"{os.cpu_count()} CPUs, load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            if args.eig:
                spectrum(name)
            if args.fmu_dir:
                path = str(Path(args.fmu_dir) / f"{name}.fmu")
            else:
                from bondgraph.equations import compile_model
                from bondgraph.export import export_fmu
                from bondgraph.lang import load_model
                path = str(Path(tmp) / f"{name}.fmu")
                export_fmu(compile_model(load_model(REPO / "robots" / f"{name}.bg")), path, overwrite=True)
            md = read_model_description(path)
            unzip = extract(path)
            outs = [v.name for v in md.modelVariables if v.causality == "output"]
            for rec in args.record:
                recorded = [n for n in outs if n.startswith("q_")] if rec == "q" else outs
                for key in args.settings:
                    label, sv = bench_fmu.SETTINGS[key]
                    best = None
                    for _ in range(max(1, args.repeat)):
                        cpu, stats, res = run(unzip, md, recorded, dict(sv), args.stop)
                        best = cpu if best is None else min(best, cpu)
                    check = "" if args.no_check else "; " + bench_fmu.check_ctl(name, res, args.stop)
                    rows.append((name, len(md.derivatives), f"{len(recorded)} ({rec})", label,
                                 args.stop / best, stats + check))
                    print(rows[-1], flush=True)
    print()
    print("| robot | states | outputs recorded | run | RTF CPU | solver statistics; errors |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, nx, rec, label, rtf, stats in rows:
        print(f"| {name} | {nx} | {rec} | {label} | {rtf:.3g} | {stats} |")


if __name__ == "__main__":
    main()

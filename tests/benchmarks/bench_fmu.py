"""FMU export benchmarks: prints a table; record the figures in docs/benchmarks.md.

Run:  python tests/benchmarks/bench_fmu.py [--repeat N]
      python tests/benchmarks/bench_fmu.py --robots [--only NAME ...] [--fmu-dir DIR] [--stop S]
             [--cases zero sine free held ctl pd] [--settings dopri5 dop853 ...] [--me]
             [--rate HZ] [--wn RAD_S]

* Export time of the DC motor and the finger: ``export_fmu`` from an
  equation system to the ``.fmu`` (description, C generation, gcc -O2,
  loading the binary to check it, zipping), best of N.
* Simulation speed with FMPy, in simulated seconds per wall-clock second:
  Model Exchange (FMPy's CVode, rtol 1e-6) and Co-Simulation (the embedded
  Dormand-Prince 5(4), DOP853, RODAS4, BDF, auto and the export default
  ``_solver`` at rtol 1e-6, atol 1e-9), output every 1 ms.
  The DC motor gets U = 12 V for 1 s; the finger gets constant joint torques
  (2, 1, 0.5, 0.2 mN m) from rest for 0.2 s.  The wall time includes FMPy's
  extraction and instantiation (about 10 ms), as an importer sees it.

With ``--robots`` (issue 9) it measures the robots instead:
``robots/upper_body.bg`` (16 DOF), ``robots/mobile_manipulator.bg`` (18) and
``robots/assistant.bg`` (56).  Each is exported with ``export_fmu`` in this
process with an empty object cache (build = wall and CPU time of the export,
gcc's CPU included, and the number of model C units), unless ``--fmu-dir``
gives FMUs exported before (``<name>.fmu``).  Each FMU is run with
``fmpy.simulate_fmu`` in Co-Simulation for ``--stop`` seconds (default 10)
with FMPy's defaults otherwise (500 output points, the DefaultExperiment
tolerance 1e-8, every ``causality="output"`` recorded: the model's own outputs unless
``--export-outputs all``), once per solver setting of
``--settings`` (default: Dormand-Prince 5(4) and DOP853 at the default
tolerance, DOP853 at ``_rtol`` 1e-6).  Input sets (``--cases``):

* ``zero``: the FMU's default inputs: every torque 0, gravity on, all at rest;
  the arms fall and swing (chaotically: the final pose depends on the tolerance).
* ``sine``: joint torques 0.2 sin(pi t + 0.3 k) N m (joint k), wheel torques 0,
  given as a table of 2001 points (FMPy interpolates it and sets the inputs
  before every communication step, so they change at every step).
* ``free``: wheel torques 0.5 N m, every joint torque 0.01 N m.
* ``held``: the joint torques that hold the robot at rest in its initial pose
  (solved from the FMU's own derivatives: der(v) is affine in tau) plus
  0.01 N m each, wheel torques 0.5 N m.

Under joint control (issue 9; thesis 3.1.5.2 and ch. 4, where the robot's
joints are driven to a goal pose by feedback of q and w):

* ``ctl``: the FMU's default inputs, for a robot whose model closes the loop
  itself: ``robots/mobile_manipulator_pd.bg`` and ``robots/assistant_pd.bg``
  (``--only mobile_manipulator_pd assistant_pd``; the same as ``zero``
  there; ``--no-check`` skips the reference run).  Checked against the C
  backend's ``simulate`` of the same model (DOP853, rtol 1e-10): the largest
  difference of the joint angles over the run, and the distance of the final
  pose from q_goal.
* ``pd``: the same PD law run by the importer on the torque-driven robot (any
  of them): an ``FMU2Slave`` loop at ``--rate`` Hz (default 1000) that reads
  q, w (and the wheel angles and rates) after each ``fmi2DoStep``, computes
  ``tau = Kp (q_goal s(t) - q) - Kd w + s(t) G(q_goal)`` (wheels: held at 0)
  and sets it before the next step (a sampled controller: the torques are
  held over each step).  Gains as in ``mobile_manipulator_pd.bg``: ``Kp = J
  wn^2``, ``Kd = 2 J wn`` (``--wn``, default 20 rad/s), J = diag(S^T M S) at
  q_goal and G from ``bondgraph.reference.mobile`` (hands and head too for the
  56-DOF robot); s is the quintic blend over 1.5 s.  Where gravity destabilises
  a joint at q_goal (dG_j/dq_j < 0), Kp_j gets 2 |dG_j/dq_j| more: without it
  the 56-DOF robot's left fingertips (J wn^2 = 6e-4 N m/rad, dG/dq = -6e-4)
  make the continuous loop unstable (eigenvalue +1.1 s^-1); with it the
  linearised loop at q_goal sampled at 1 kHz has spectral radius 0.994 (at
  250 Hz 6.7: unstable; the 18-DOF robot: 0.993 at 1 kHz, 0.972 at 250 Hz,
  unstable at 100 Hz).  Checked: the distance of the final pose from q_goal.

Real-time factor = simulated seconds / seconds of the run (instantiation,
FMPy's loop, termination; the FMU is extracted once before), in wall-clock
and in CPU time of this process (``time.process_time``: the machine is
shared).  The solver statistics (accepted and rejected steps, evaluations of
the model's derivatives) come from the FMU's ``logCalls`` message at
``fmi2Terminate``.  ``--breakdown`` splits the CPU time into ``fmi2DoStep``
(the embedded solver and the model C), FMPy's recording of the outputs
(``Recorder.sample``: ``fmi2GetReal`` and FMPy's Python around it) and the
rest (instantiation, FMPy's loop).  ``--outputs model`` records only the
top-level model's own outputs (names without a dot), ``--outputs q`` only the
joint angles, instead of every output (FMPy's default).  Note that FMPy's
default output interval gives 1000 points for a 5 s run and 500 for 10 s.  ``--me`` adds a Model Exchange run (FMPy's CVode) of
``--me-stop`` seconds.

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


ROBOTS = (("upper_body", 16), ("mobile_manipulator", 18), ("mobile_manipulator_pd", 18), ("assistant", 56),
          ("assistant_pd", 56))

#: the goal pose of the controlled runs (rows of R.upper_body; CHOSEN, as in robots/mobile_manipulator_pd.bg)
Q_GOAL_BODY = (0.3, 0.2, 0.5, -0.4, 0.3, 0.8, 0.2, 0.4, 0.1, -0.5, -0.4, -0.3, 0.8, -0.2, 0.4, -0.1)
T_MOVE = 1.5


def q_goal_of(name: str) -> float:
    """Goal angle of joint ``name`` (``w1``, ``rh_i2``, ``n1`` ...): fingers flexed 0.3 rad at joints 2-4,
    the head turned a little (CHOSEN)."""
    body = "w1 w2 r1 r2 r3 r4 r5 r6 r7 l1 l2 l3 l4 l5 l6 l7".split()
    if name in body:
        return Q_GOAL_BODY[body.index(name)]
    if name[:3] in ("rh_", "lh_"):
        return 0.0 if name.endswith("1") else 0.3
    return {"n1": 0.2, "n2": 0.1, "er1": 0.1, "er2": 0.05, "el1": 0.1, "el2": 0.05}[name]


def blend(t: float) -> float:
    """The quintic 0 -> 1 over T_MOVE (zero rate and acceleration at both ends)."""
    s = min(t / T_MOVE, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def pd_gains(names: list[str], wn: float):
    """(q_goal, Kp, Kd, G(q_goal), (Kp, Kd) of the wheels) for the joints ``names`` from the Lagrange reference."""
    from bondgraph.reference.mobile import MobileManipulator

    big = any(n[:3] in ("rh_", "lh_", "n1") for n in names)
    ref = MobileManipulator.from_robot(hands=big, head=big)
    missing = set(names) - set(ref.body_names)
    if missing:
        raise SystemExit(f"no reference coordinates for {sorted(missing)}")
    goal = np.array([q_goal_of(n) for n in ref.body_names])
    q = np.zeros(ref.n_coordinates)
    q[ref.n_coordinates - len(goal):] = goal
    m = np.diag(ref.reduced_mass_matrix(q))
    off = ref.n_coordinates - len(goal)
    g = ref.gravity(q)[off:]
    # dG_j/dq_j: where gravity pulls a joint away from the goal (a negative stiffness: the 56-DOF robot's
    # left fingertips, whose J wn^2 it cancels), Kp gets twice that on top, else the loop is unstable
    kg = np.empty(len(goal))
    for k in range(len(goal)):
        dq = np.zeros(ref.n_coordinates)
        dq[off + k] = 1e-6
        kg[k] = (ref.gravity(q + dq)[off + k] - ref.gravity(q - dq)[off + k]) / 2e-6
    idx = [ref.body_names.index(n) for n in names]
    j = m[2:][idx]
    kp = j * wn ** 2 + 2.0 * np.maximum(0.0, -kg[idx])
    return goal[idx], kp, 2.0 * j * wn, g[idx], (m[0] * wn ** 2, 2.0 * m[0] * wn)


def run_pd_loop(unzip: str, md, stop: float, rate: float, wn: float, start_values: dict):
    """(wall s, CPU s, statistics, times, q history, q_goal) of the importer-side PD loop at ``rate`` Hz."""
    from fmpy.fmi2 import FMU2Slave

    vr = {v.name: v.valueReference for v in md.modelVariables}
    joints = [n[2:] for n in vr if n.startswith("q_") and "tau_" + n[2:] in vr]
    goal, kp, kd, g, (kpw, kdw) = pd_gains(joints, wn)
    q_vr = [vr["q_" + n] for n in joints]
    w_vr = [vr["w_" + n] for n in joints]
    wheel_vr = [vr[n] for n in ("theta_r", "theta_l", "omega_r", "omega_l")]
    read = q_vr + w_vr + wheel_vr
    tau_vr = [vr["tau_" + n] for n in joints] + [vr["tau_wheel_r"], vr["tau_wheel_l"]]
    nj = len(joints)
    messages: list[str] = []

    def logger(_env, _name, _status, _category, message):
        messages.append(message.decode() if isinstance(message, bytes) else str(message))

    from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
    import fmpy

    dt = 1.0 / rate
    n = int(round(stop * rate))
    qs = np.empty((n + 1, nj))
    w0, c0 = time.perf_counter(), time.process_time()
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="pd")
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmpy.fmi2.fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    cb.freeMemory = fmpy.fmi2.fmi2CallbackFreeMemoryTYPE(fmpy.free)
    fmu.instantiate(callbacks=cb)
    tol = float(md.defaultExperiment.tolerance) if md.defaultExperiment and md.defaultExperiment.tolerance else None
    fmu.setupExperiment(tolerance=tol, startTime=0.0, stopTime=stop)
    fmu.enterInitializationMode()
    for k, v in start_values.items():
        (fmu.setInteger if k == "_solver" else fmu.setReal)([vr[k]], [v])
    fmu.exitInitializationMode()
    t = 0.0
    for k in range(n):
        y = np.array(fmu.getReal(read))
        qs[k] = y[:nj]
        s = blend(t)
        tau = kp * (goal * s - y[:nj]) - kd * y[nj:2 * nj] + s * g
        tw = -kpw * y[2 * nj:2 * nj + 2] - kdw * y[2 * nj + 2:]
        fmu.setReal(tau_vr, list(tau) + list(tw))
        fmu.doStep(t, dt)
        t = (k + 1) * dt
    qs[n] = fmu.getReal(q_vr)
    fmu.setDebugLogging(True, ["logCalls"])
    fmu.terminate()
    fmu.freeInstance()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    stats = next((m.split(": ", 1)[1] for m in reversed(messages) if "accepted steps" in m), "")
    return wall, cpu, stats, np.arange(n + 1) * dt, qs, goal


_CTL_REFERENCE: dict = {}


def check_ctl(name: str, res, stop: float) -> str:
    """The in-model controller's run against the C backend (DOP853, rtol 1e-10) and q_goal."""
    from bondgraph.lang import load_model
    from bondgraph.simulate import SolverOptions, simulate

    key = (name, stop, len(res["time"]))
    if key not in _CTL_REFERENCE:
        system = compile_model(load_model(REPO / "robots" / f"{name}.bg"))
        _CTL_REFERENCE[key] = simulate(system, stop, times=list(res["time"]), backend="c",
                                       options=SolverOptions(method="DOP853", rtol=1e-10, atol=1e-12))
    ref = _CTL_REFERENCE[key]
    names = [n for n in res.dtype.names if n.startswith("q_")]
    diff = max(float(np.max(np.abs(res[n] - ref[n]))) for n in names)
    goal = max(abs(float(res[n][-1]) - q_goal_of(n[2:])) for n in names)
    return f"max |q_FMU - q_C| {diff:.1e} rad; final max |q - q_goal| {goal:.1e} rad"


def holding_torques(path: str, names: list[str]) -> dict[str, float]:
    """Joint torques with der(v) = 0 at the initial state (wheel torques 0), by least squares."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(path)
    unzip = extract(path)
    fmu = FMU2Model(guid=md.guid, unzipDirectory=unzip,
                    modelIdentifier=md.modelExchange.modelIdentifier, instanceName="hold")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.enterContinuousTimeMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    dvr = [d.variable.valueReference for d in md.derivatives]
    joints = [n for n in names if not n.startswith("tau_wheel")]

    def der(tau):
        fmu.setReal([vr[n] for n in names], [tau.get(n, 0.0) for n in names])
        return np.array(fmu.getReal(dvr))

    f0 = der({})
    cols = [der({n: 1.0}) - f0 for n in joints]
    fmu.terminate()
    fmu.freeInstance()
    tau, *_ = np.linalg.lstsq(np.array(cols).T, -f0, rcond=None)
    return dict(zip(joints, tau))


def robot_inputs(path: str, names: list[str], case: str, stop: float):
    """The input table of ``case`` (None: the FMU's default inputs)."""
    if case == "zero":
        return None
    if case == "sine":
        ts = np.linspace(0.0, stop, 2001)
        cols = [np.zeros_like(ts) if n.startswith("tau_wheel") else 0.2 * np.sin(np.pi * ts + 0.3 * k)
                for k, n in enumerate(names)]
        return np.array(list(zip(ts, *cols)), dtype=[("time", float)] + [(n, float) for n in names])
    base = holding_torques(path, names) if case == "held" else {}
    values = {n: 0.5 if n.startswith("tau_wheel") else base.get(n, 0.0) + 0.01 for n in names}
    return inputs(names, [values[n] for n in names], stop)


#: (label, start values) of the Co-Simulation runs
SETTINGS = {
    "default": ("CS, the FMU's defaults (no start values)", {}),
    "dopri5": ("CS dopri5, default tol", {"_solver": 0}),
    "dop853": ("CS DOP853, default tol", {"_solver": 2}),
    "dop853-1e-6": ("CS DOP853, rtol 1e-6", {"_solver": 2, "_rtol": 1e-6}),
    "dopri5-1e-6": ("CS dopri5, rtol 1e-6", {"_solver": 0, "_rtol": 1e-6}),
    "bdf": ("CS BDF, default tol", {"_solver": 3}),
    "auto": ("CS auto (DOP853/BDF by stiffness), default tol", {"_solver": 4}),
    "auto-1e-6": ("CS auto, rtol 1e-6", {"_solver": 4, "_rtol": 1e-6}),
    "bdf-1e-6": ("CS BDF, rtol 1e-6", {"_solver": 3, "_rtol": 1e-6}),
}


def recorded_outputs(md, which: str = "all") -> list[str]:
    """The outputs FMPy records: ``all`` (every ``causality="output"``: the model's own since
    ``export_fmu(outputs="model")``, all 220 of the 18-DOF PD robot with ``--export-outputs all``),
    ``model`` (the top-level model's own, names without a dot: its 57) or ``q`` (the joint angles
    ``q_*`` only, which the ``ctl`` check needs)."""
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    if which == "model":
        return [n for n in outs if "." not in n]
    if which == "q":
        return [n for n in outs if n.startswith("q_")]
    return outs


#: CPU seconds of the last :func:`run_robot`: inside ``fmi2DoStep`` (the embedded solver and the model
#: C), inside FMPy's ``Recorder.sample`` (``fmi2GetReal`` of the recorded outputs and FMPy's Python
#: around it) and the points recorded
BREAKDOWN: dict = {}


def run_robot(unzip: str, md, table, fmi_type: str, stop: float, start_values=None, outputs: str = "all"):
    """(wall s, CPU s, solver statistics text, result) of one fmpy run of the extracted FMU.

    Also fills :data:`BREAKDOWN` (CPU time in ``doStep`` and in the recorder; the
    wrappers that measure it cost about 1 us per call)."""
    from fmpy import instantiate_fmu
    import fmpy.simulation as fsim

    outs = recorded_outputs(md, outputs)
    messages: list[str] = []

    def logger(_env, _name, _status, _category, message):
        messages.append(message.decode() if isinstance(message, bytes) else str(message))

    spent = {"doStep": 0.0, "sample": 0.0, "points": 0}
    original_sample = fsim.Recorder.sample

    def timed_sample(self, t, force=False):
        c = time.process_time()
        original_sample(self, t, force)
        spent["sample"] += time.process_time() - c
        spent["points"] += 1

    w0, c0 = time.perf_counter(), time.process_time()
    fmu = instantiate_fmu(unzip, md, fmi_type=fmi_type, logger=logger)
    if fmi_type == "CoSimulation":
        original_step = fmu.doStep

        def timed_step(*args, **kwargs):
            c = time.process_time()
            out = original_step(*args, **kwargs)
            spent["doStep"] += time.process_time() - c
            return out

        fmu.doStep = timed_step
    fsim.Recorder.sample = timed_sample
    try:
        res = simulate_fmu(unzip, fmi_type=fmi_type, stop_time=stop, input=table, output=outs,
                           start_values=start_values or {}, fmu_instance=fmu, model_description=md,
                           terminate=False)
    finally:
        fsim.Recorder.sample = original_sample
    if fmi_type == "CoSimulation":
        fmu.setDebugLogging(True, ["logCalls"])
    fmu.terminate()
    fmu.freeInstance()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    stats = next((m.split(": ", 1)[1] for m in reversed(messages) if "accepted steps" in m), "")
    BREAKDOWN.clear()
    BREAKDOWN.update(spent, outputs=len(outs), cpu=cpu)
    return wall, cpu, stats, res


def breakdown_text() -> str:
    """``BREAKDOWN`` as text: CPU in doStep, in recording, the rest (instantiation, FMPy's loop)."""
    b = BREAKDOWN
    rest = b["cpu"] - b["doStep"] - b["sample"]
    return (f"CPU {b['cpu'] * 1e3:.0f} ms = doStep {b['doStep'] * 1e3:.0f} + recording {b['sample'] * 1e3:.0f} "
            f"({b['outputs']} outputs x {b['points']} points) + rest {rest * 1e3:.0f}")


def _export_timed(system, path: str, cache: Path, outputs: str = "model") -> tuple[float, float, int]:
    """(wall s, CPU s with gcc, model C units) of a cold export."""
    import os
    import resource
    import zipfile

    old = os.environ.get("BONDGRAPH_CACHE_DIR")
    os.environ["BONDGRAPH_CACHE_DIR"] = str(cache)
    try:
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        w0, c0 = time.perf_counter(), time.process_time()
        export_fmu(system, path, overwrite=True, outputs=outputs)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu += (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    finally:
        if old is None:
            del os.environ["BONDGRAPH_CACHE_DIR"]
        else:
            os.environ["BONDGRAPH_CACHE_DIR"] = old
    with zipfile.ZipFile(path) as zf:
        units = sum(1 for n in zf.namelist() if n.startswith("sources/model"))
    return wall, cpu, units


def main_robots(args) -> None:
    import os

    from fmpy import extract, read_model_description

    from bondgraph.lang import load_model

    print(f"# bondgraph robot FMUs, {time.strftime('%Y-%m-%d %H:%M')} UTC, {platform.platform()}, "
          f"{os.cpu_count()} CPUs, load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, dof in ROBOTS:
            if args.only and name not in args.only:
                continue
            build = "-"
            if args.fmu_dir:
                path = str(Path(args.fmu_dir) / f"{name}.fmu")
            else:
                system = compile_model(load_model(REPO / "robots" / f"{name}.bg"))
                path = str(Path(tmp) / f"{name}.fmu")
                wall, cpu, units = _export_timed(system, path, Path(tmp) / f"cache-{name}", args.export_outputs)
                build = f"{wall:.0f} / {cpu:.0f} ({units} units)"
                print(name, "build wall / CPU (s):", build, flush=True)
            md = read_model_description(path)
            unzip = extract(path)
            names = [v.name for v in md.modelVariables if v.causality == "input"]
            nx = len(md.derivatives)
            for case in args.cases:
                runs = [(SETTINGS[k][0], "CoSimulation", args.stop, SETTINGS[k][1]) for k in args.settings]
                if case == "pd":
                    for label, _fmi_type, stop, sv in runs:
                        wall, cpu, stats, _t, qs, goal = run_pd_loop(unzip, md, stop, args.rate, args.wn, dict(sv))
                        check = f"final max |q - q_goal| {np.max(np.abs(qs[-1] - goal)):.1e} rad"
                        rows.append((name, dof, nx, build, f"pd {args.rate:g} Hz", label, stop / wall, stop / cpu,
                                     f"{stats}; {check}"))
                        print(rows[-1], flush=True)
                        build = ""
                    continue
                table = None if case == "ctl" else robot_inputs(path, names, case, args.stop)
                if args.me:
                    runs.append(("ME (CVode, default tol)", "ModelExchange", args.me_stop, None))
                for label, fmi_type, stop, sv in runs:
                    wall, cpu, stats, res = run_robot(unzip, md, table, fmi_type, stop, sv, args.outputs)
                    if args.breakdown:
                        stats = f"{stats}; {breakdown_text()}"
                    if case == "ctl" and name.endswith("_pd") and fmi_type == "CoSimulation" and not args.no_check:
                        stats = f"{stats}; {check_ctl(name, res, stop)}"
                    rows.append((name, dof, nx, build, case, label, stop / wall, stop / cpu, stats))
                    print(rows[-1], flush=True)
                    build = ""
    print()
    print("| robot | DOF | states | FMU build wall / CPU (s) | inputs | run | RTF wall | RTF CPU | solver statistics |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, dof, nx, build, case, label, rw, rc, stats in rows:
        print(f"| {name} | {dof} | {nx} | {build} | {case} | {label} | {rw:.3g} | {rc:.3g} | {stats} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure, best kept (default 3)")
    ap.add_argument("--robots", action="store_true", help="the robots of issue 9 instead")
    ap.add_argument("--only", nargs="*", default=["mobile_manipulator", "assistant"],
                    help="with --robots: these robots only (default: the 18- and 56-DOF robots; "
                         "upper_body and mobile_manipulator_pd too)")
    ap.add_argument("--fmu-dir", help="with --robots: use <dir>/<robot>.fmu, do not build")
    ap.add_argument("--cases", nargs="*", default=["zero", "sine"],
                    choices=["zero", "sine", "free", "held", "ctl", "pd"],
                    help="with --robots: input sets (zero sine free held; ctl: the model's own controller; "
                         "pd: the importer's PD loop)")
    ap.add_argument("--no-check", action="store_true", help="with --cases ctl: no C-backend reference run")
    ap.add_argument("--rate", type=float, default=1000.0, help="with --cases pd: controller rate [Hz] (1000)")
    ap.add_argument("--wn", type=float, default=20.0, help="with --cases pd: closed-loop frequency [rad/s] (20)")
    ap.add_argument("--settings", nargs="*", default=["dopri5", "dop853", "dop853-1e-6"],
                    choices=sorted(SETTINGS), help="with --robots: Co-Simulation solver settings")
    ap.add_argument("--stop", type=float, default=10.0, help="with --robots: CS run [s] (10)")
    ap.add_argument("--outputs", choices=["all", "model", "q"], default="all",
                    help="with --robots: the outputs FMPy records (all: every causality=output, FMPy's "
                         "default; model: the top-level model's own, names without a dot; q: the joint angles)")
    ap.add_argument("--export-outputs", choices=["model", "all"], default="model",
                    help="with --robots: export_fmu(outputs=...) of the FMUs built here (model: components' "
                         "outputs are locals, the default; all: every output causality=output, as before)")
    ap.add_argument("--breakdown", action="store_true",
                    help="with --robots: print the CPU time in fmi2DoStep, in FMPy's recording and the rest")
    ap.add_argument("--me", action="store_true", help="with --robots: also a Model Exchange run")
    ap.add_argument("--me-stop", type=float, default=2.0, help="with --robots: ME run [s] (2)")
    args = ap.parse_args()
    if args.robots:
        main_robots(args)
        return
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
                              ("CS DOP853", dict(fmi_type="CoSimulation",
                                                 start_values={"_solver": 2, "_rtol": 1e-6, "_atol": 1e-9})),
                              ("CS RODAS4", dict(fmi_type="CoSimulation",
                                                 start_values={"_solver": 1, "_rtol": 1e-6, "_atol": 1e-9})),
                              ("CS BDF", dict(fmi_type="CoSimulation",
                                              start_values={"_solver": 3, "_rtol": 1e-6, "_atol": 1e-9})),
                              ("CS auto", dict(fmi_type="CoSimulation",
                                               start_values={"_solver": 4, "_rtol": 1e-6, "_atol": 1e-9})),
                              ("CS default", dict(fmi_type="CoSimulation",
                                                  start_values={"_rtol": 1e-6, "_atol": 1e-9}))):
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

"""The robots as FMUs (issue 9): agreement with ``simulate()``, validation, the build cache.

* ``robots/mobile_manipulator.bg`` (18 DOF, 39 states, mass-matrix model) is
  exported once (Model Exchange + Co-Simulation) and run through FMPy from
  rest for ``STOP`` = 0.5 s with constant wheel torques (0.5 N m each) and
  small joint torques (0.01 N m each), outputs every 10 ms.  Reference:
  ``bondgraph.simulate`` of the same equation system, DOP853 at rtol 1e-11,
  atol 1e-12 (its error is far below the FMU's).  Error measure: the largest
  deviation of each output over the run, divided by the largest magnitude of
  that output (outputs that stay below 1e-9 are compared absolutely).

  Tolerances, from the solver tolerances:
    - Co-Simulation runs the embedded Dormand-Prince at the DefaultExperiment
      tolerance (rtol 1e-8, atol 1e-9, error per step <= 1 in the RMS norm of
      ``err / (atol + rtol |x|)``).  Over the ~250 steps of the run the local
      errors add up to at most ~100 rtol in the worst component (RMS norm:
      one component may carry sqrt(39) times the mean), so 1e-6.  Seen:
      5.0e-8 (worst output, an angular velocity of the right wrist), median
      5.2e-9.
    - Model Exchange runs FMPy's CVode at the DefaultExperiment tolerance 1e-8
      (atol = rtol * nominal); ``docs/fmu.md`` records CVode at 10 to 100 times
      less accurate than its rtol, so 1e-5.  Seen: 8.1e-7, median 1.7e-7.
    The reference against itself at rtol 1e-12: 9.3e-11.
  Both FMUs pass ``fmpy.validation.validate_fmu``.  The build costs about 20 s
  of CPU (gcc on 26 k lines of model C) and the reference another compile, so
  these tests are marked slow.
* Co-Simulation carries the last derivative of a step over to the next one;
  an input change between steps must drop it: the DC motor with its voltage
  switched off half way agrees with ``simulate()`` with the same switch.
* ``build_fmu`` caches compiled objects: a second export of the same model
  reuses every object, another model reuses the runtime's solver object, and a
  damaged cache entry is compiled again instead of being linked.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from bondgraph.equations import compile_model
from bondgraph.lang import load_model
from bondgraph.simulate import SolverOptions, simulate

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "robots" / "mobile_manipulator.bg"
MOTOR = REPO / "robots" / "dc_motor.bg"
STOP, STEP = 0.5, 0.01
WHEEL, JOINT = 0.5, 0.01  # N m
AGREEMENT = 1e-5  # DC motor (as tests/test_fmu_defaults.py)
ROBOT_AGREEMENT = {"CoSimulation": 1e-6, "ModelExchange": 1e-5}  # see the module docstring


def _need_tools():
    pytest.importorskip("fmpy")
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")


def _robot_inputs(names):
    return {n: (WHEEL if n.startswith("tau_wheel") else JOINT) for n in names}


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    _need_tools()
    from bondgraph.export import export_fmu

    system = compile_model(load_model(ROBOT))
    path = export_fmu(system, tmp_path_factory.mktemp("fmu_robot") / "robot.fmu")
    values = _robot_inputs(system.input_names)
    ref = simulate(system, STOP, step=STEP, inputs=values,
                   options=SolverOptions(method="DOP853", rtol=1e-11, atol=1e-12))
    return system, path, values, ref


def _errors(res, ref, names):
    out = {}
    for n in names:
        scale = float(np.max(np.abs(ref[n])))
        diff = float(np.max(np.abs(res[n] - ref[n])))
        out[n] = diff / scale if scale > 1e-9 else diff
    return out


def _run(path, system, values, fmi_type):
    from fmpy import simulate_fmu

    names = system.input_names
    table = np.array([(0.0, *[values[n] for n in names]), (STOP, *[values[n] for n in names])],
                     dtype=[("time", float)] + [(n, float) for n in names])
    # no tolerance given: FMPy takes the DefaultExperiment tolerance (1e-8)
    return simulate_fmu(str(path), fmi_type=fmi_type, stop_time=STOP, output_interval=STEP,
                        input=table, output=system.output_names)


@pytest.mark.slow
def test_robot_fmu_passes_fmpy_validation(robot):
    from fmpy.validation import validate_fmu

    _system, path, _values, _ref = robot
    assert validate_fmu(str(path)) == []


@pytest.mark.slow
@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_robot_fmu_agrees_with_simulate(robot, fmi_type):
    system, path, values, ref = robot
    res = _run(path, system, values, fmi_type)
    assert len(res) == len(ref.time)
    assert np.allclose(res["time"], ref.time, rtol=0, atol=1e-12)
    errors = _errors(res, ref, system.output_names)
    worst = max(errors, key=errors.get)
    assert errors[worst] < ROBOT_AGREEMENT[fmi_type], (worst, errors[worst])
    # the run is not trivial: the platform moved and the arms swung
    assert abs(ref["x_c"][-1]) > 1e-3 and max(abs(ref[f"q_r{i}"][-1]) for i in range(1, 8)) > 1e-2


def test_input_change_between_steps_drops_the_carried_derivative(tmp_path):
    _need_tools()
    from fmpy import simulate_fmu

    from bondgraph.export import export_fmu

    system = compile_model(load_model(MOTOR))
    path = export_fmu(system, tmp_path / "motor.fmu")
    stop, step, t_off = 0.05, 1e-4, 0.025
    # U = 12 V until t_off, then 0 (FMPy holds the table's value before a repeated time)
    table = np.array([(0.0, 12.0), (t_off, 12.0), (t_off, 0.0), (stop, 0.0)],
                     dtype=[("time", float), ("U", float)])
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=stop, output_interval=step,
                       input=table, output=system.output_names)
    ref = simulate(system, stop, step=step,
                   inputs={"U": ([0.0, t_off, t_off, stop], [12.0, 12.0, 0.0, 0.0])},
                   options=SolverOptions(method="DOP853", rtol=1e-11, atol=1e-14))
    errors = _errors(res, ref, system.output_names)
    assert max(errors.values()) < AGREEMENT, errors


def test_objects_are_cached_and_damaged_entries_rebuilt(tmp_path, monkeypatch):
    _need_tools()
    from bondgraph import cache
    from bondgraph.export import export_fmu

    folder = tmp_path / "cache"
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(folder))
    system = compile_model(load_model(MOTOR))
    said: list[str] = []
    export_fmu(system, tmp_path / "a.fmu", progress=said.append)
    # the model C is compiled first, for the state nominals; the FMU build reuses its object
    assert "compiling model.c" in said and "compiling bg_fmu.c, bg_solvers.c" in said
    entries = sorted(folder.glob("fmu_*.o"))
    assert len(entries) == 3 and all(cache.verify_file(e) for e in entries)

    said.clear()
    export_fmu(system, tmp_path / "b.fmu", progress=said.append)
    assert "compiled objects reused from the cache" in said

    # damage every entry: nothing damaged is linked, everything is compiled again
    for e in entries:
        e.write_bytes(b"\x7fELF garbage")
    said.clear()
    out = export_fmu(system, tmp_path / "c.fmu", progress=said.append)
    assert "compiling model.c" in said and "compiling bg_fmu.c, bg_solvers.c" in said
    assert all(cache.verify_file(e) for e in entries)
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(out)) == []

"""FMUs of split model C (issue 9) and the DOP853 Co-Simulation solver.

* A model forced into several translation units (a tiny ``$BONDGRAPH_C_CHUNK``,
  as in ``tests/test_c_split.py``) is exported as an FMU: ``sources/`` holds
  ``model.c``, ``model_1.c`` ... and ``<SourceFiles>`` lists every one of
  them; fmpy's Co-Simulation run agrees with scipy (DOP853, rtol 1e-11) to
  the tolerance of a tight CS run, and a binary rebuilt by hand from the
  listed sources alone gives the same numbers to the last bit.
* ``bg_ode_dop853`` (``fmu/runtime/bg_solvers.c``, called through ctypes):
  the damped oscillator against ``expm`` (relative 1e-9 at rtol 1e-11), and
  its order: with fixed steps h, 2h, 4h the error falls like h^8 (observed
  order within 7.4-8.6; Dormand-Prince 5(4) gives 5, which shows the check
  tells them apart); 12 evaluations per step, FSAL.  Stepping past the
  output points (``overshoot``, x from the dense output) against ``expm``
  (300 x rtol) with at least 3 times fewer evaluations than ending on each
  point.
* Co-Simulation steps past the communication points while the input stays
  and restarts on its change: the oscillator FMU with a step of F at 1 s
  against the analytic solution (100 x rtol) with fewer than a third as many
  internal steps as output points.
* The gcc time limit (``$BONDGRAPH_CC_TIMEOUT``) gives a clear ExportError.
"""
from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bondgraph.errors import ExportError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RUNTIME = REPO / "fmu" / "runtime"

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))


# ---------------------------------------------------------------------------
# the solvers through ctypes
# ---------------------------------------------------------------------------

# the whole bg_ode of fmu/runtime/bg_solvers.h, field by field: a copy of only its first fields
# (as here before the stiffness-detection fields were added) let the solvers read and write past
# the end of the ctypes structure
from test_fmu_solvers import Ode  # noqa: E402


RHS = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double,
                       ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double))


@pytest.fixture(scope="module")
def solvers(tmp_path_factory):
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    lib = tmp_path_factory.mktemp("solvers") / "bg_solvers.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-std=c99", "-I", str(RUNTIME),
                    str(RUNTIME / "bg_solvers.c"), "-o", str(lib), "-lm"], check=True)
    so = ctypes.CDLL(str(lib))
    so.bg_ode_work_doubles.restype = ctypes.c_size_t
    so.bg_ode_work_doubles.argtypes = [ctypes.c_int]
    for name in ("bg_ode_dopri5", "bg_ode_dop853"):
        getattr(so, name).argtypes = [ctypes.POINTER(Ode), RHS, ctypes.c_void_p, ctypes.c_double,
                                      ctypes.c_double, ctypes.POINTER(ctypes.c_double)]
    return so


def linear_rhs(A: np.ndarray):
    n = A.shape[0]

    def f(_ctx, _t, x, dx):
        v = np.ctypeslib.as_array(x, (n,))
        np.ctypeslib.as_array(dx, (n,))[:] = A @ v
        return 0

    return RHS(f)


def integrate(so, method: str, A: np.ndarray, x0, times, *, rtol, atol, h=0.0, max_step=0.0,
              overshoot=False):
    """x at ``times`` (the first is the start), one solver call per interval, FSAL carried
    (with ``overshoot``: steps pass the times, which are interpolated)."""
    n = A.shape[0]
    work = (ctypes.c_double * so.bg_ode_work_doubles(n))()
    iwork = (ctypes.c_int * n)()
    f0 = (ctypes.c_double * n)()
    ode = Ode(n=n, rtol=rtol, atol=atol, max_step=max_step, h=h, max_steps=0, work=work, iwork=iwork, f0=f0,
              overshoot=int(overshoot), t_end=math.inf)
    x = (ctypes.c_double * n)(*x0)
    rhs = linear_rhs(A)
    out = [np.array(x0, float)]
    for t0, t1 in zip(times[:-1], times[1:]):
        rc = getattr(so, method)(ctypes.byref(ode), rhs, None, t0, t1, x)
        assert rc == 0
        out.append(np.array(x[:]))
    return np.array(out), ode


def oscillator(omega=3.0, zeta=0.1):
    return np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])


def test_dop853_oscillator_matches_expm(solvers):
    A = oscillator()
    x0 = [1.0, -0.5]
    times = np.linspace(0.0, 5.0, 51)
    xs, ode = integrate(solvers, "bg_ode_dop853", A, x0, times, rtol=1e-11, atol=1e-13)
    exact = np.array([expm(A * t) @ x0 for t in times])
    err = np.max(np.abs(xs - exact)) / np.max(np.abs(exact))
    assert err < 1e-9, err
    assert ode.n_rejected <= ode.n_accepted // 5
    # FSAL: 12 evaluations per accepted step (11 per rejected one), one at the start,
    # the initial-step estimate's one, and nothing else; the last call's FSAL evaluation
    # at its end point is left to a next call (there is none)
    assert ode.n_rhs == 1 + 1 + 12 * ode.n_accepted + 11 * ode.n_rejected - 1


def test_dop853_is_cheaper_than_dopri5_at_tight_tolerance(solvers):
    """The reason to have it: at rtol 1e-10 it needs far fewer evaluations for the same accuracy."""
    A = np.array([[0.0, 1.0, 0.0], [-4.0, -0.1, 1.0], [0.0, -1.0, -0.3]])
    x0 = [1.0, 0.0, 0.5]
    times = np.linspace(0.0, 10.0, 11)
    exact = np.array([expm(A * t) @ x0 for t in times])
    evals = {}
    for method in ("bg_ode_dopri5", "bg_ode_dop853"):
        xs, ode = integrate(solvers, method, A, x0, times, rtol=1e-10, atol=1e-12)
        assert np.max(np.abs(xs - exact)) < 1e-7
        evals[method] = ode.n_rhs
    assert evals["bg_ode_dop853"] < 0.6 * evals["bg_ode_dopri5"], evals


@pytest.mark.parametrize("method", ["bg_ode_dopri5", "bg_ode_dop853"])
def test_stepping_past_output_points_interpolates_accurately(solvers, method):
    """overshoot: steps longer than the output interval, x at the outputs from the dense output
    (order 4 for DOPRI5, 7 for DOP853), against expm to a bound set by the tolerance."""
    A = oscillator(omega=2.0, zeta=0.05)
    x0 = [0.3, 1.0]
    times = np.linspace(0.0, 6.0, 601)  # outputs every 10 ms
    exact = np.array([expm(A * t) @ x0 for t in times])
    rtol = 1e-8
    plain, ode_plain = integrate(solvers, method, A, x0, times, rtol=rtol, atol=1e-12)
    past, ode_past = integrate(solvers, method, A, x0, times, rtol=rtol, atol=1e-12, overshoot=True)
    scale = np.max(np.abs(exact))
    for xs in (plain, past):
        assert np.max(np.abs(xs - exact)) / scale < 300 * rtol
    # the steps are set by the tolerance alone: far fewer than one per output
    assert ode_past.n_accepted < len(times) // 3 < ode_plain.n_accepted
    assert ode_past.n_rhs < ode_plain.n_rhs / 3


@pytest.mark.parametrize("method,order", [("bg_ode_dop853", 8), ("bg_ode_dopri5", 5)])
def test_observed_order(solvers, method, order):
    """Fixed steps (tolerance so loose that every step is accepted, max_step = h): error ~ h^order."""
    A = np.array([[0.0, 1.0], [-1.0, 0.0]])  # x'' = -x
    x0, T = [1.0, 0.0], 2.0
    exact = expm(A * T) @ x0
    errors = []
    steps = (4, 8, 16) if order == 8 else (8, 16, 32)
    for n in steps:
        h = T / n
        xs, ode = integrate(solvers, method, A, x0, [0.0, T], rtol=1e6, atol=1e6, h=h, max_step=h)
        assert ode.n_accepted == n and ode.n_rejected == 0
        errors.append(np.max(np.abs(xs[-1] - exact)))
    observed = [math.log2(a / b) for a, b in zip(errors, errors[1:])]
    assert all(order - 0.6 < p < order + 0.6 for p in observed), (errors, observed)


# ---------------------------------------------------------------------------
# FMUs of split model C
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def split_fmu(tmp_path_factory):
    """pendulum2 (a state-dependent mass matrix) exported with chunks of 6 lines: several units."""
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    pytest.importorskip("fmpy")
    from test_c_backend import pendulum2

    from bondgraph.export import export_fmu

    system = pendulum2()
    said: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BONDGRAPH_C_CHUNK", "6")
        mp.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))
        path = export_fmu(system, tmp_path_factory.mktemp("split") / "pendulum2.fmu", progress=said.append)
    return system, path, said


def _listed_sources(path) -> list[str]:
    from fmpy import read_model_description

    md = read_model_description(str(path))
    files = md.coSimulation.sources if hasattr(md.coSimulation, "sources") else None
    if not files:
        files = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    return list(files)


@needs_gcc
def test_split_model_c_is_several_listed_sources_and_runs(split_fmu):
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu
    from test_fmu_export import REFERENCE, TIGHT_CS, max_rel_error

    from bondgraph.simulate import simulate

    system, path, said = split_fmu
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        units = sorted(n for n in names if n.startswith("sources/model"))
        texts = {n: zf.read(n).decode() for n in units}
    assert len(units) >= 3 and "sources/model.c" in units and "sources/model_1.c" in units
    assert all("@bg-unit" not in t for t in texts.values())  # each file is one unit
    listed = _listed_sources(path)
    assert sorted(f"sources/{n}" for n in listed if n.startswith("model")) == units
    assert {"bg_fmu.c", "bg_solvers.c"} <= set(listed)
    assert any(m.startswith("compiled model_1.c (") for m in said)  # progress per unit
    assert validate_fmu(str(path)) == []

    stop, h = 2.0, 0.01
    ref = simulate(system, stop, step=h, options=REFERENCE, backend="numpy")
    names = system.output_names
    for solver in (0, 2):
        res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=stop, output_interval=h,
                           output=names, start_values={**TIGHT_CS, "_solver": solver})
        # TIGHT_CS is rtol 1e-10: a global error of 1e-7 (relative to each signal's
        # largest magnitude) leaves a margin of 1000
        assert max_rel_error(res, ref, names) < 1e-7, solver
    moved = [np.ptp(ref[n]) for n in names]
    assert max(moved) > 0.1  # the pendulum swings: not a trivial agreement at rest


@needs_gcc
def test_source_fmu_of_split_model_rebuilds_from_listed_sources(split_fmu, tmp_path):
    from fmpy import extract, read_model_description, simulate_fmu

    from bondgraph.export.fmu import fmi_headers_dir

    _system, path, _said = split_fmu
    run = dict(fmi_type="CoSimulation", stop_time=1.0, output_interval=0.01,
               start_values={"_rtol": 1e-9, "_atol": 1e-12})
    before = simulate_fmu(str(path), **run)
    unzip = Path(extract(str(path), unzipdir=str(tmp_path / "unzipped")))
    md = read_model_description(str(unzip))
    target = unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    target.unlink()
    files = _listed_sources(unzip)
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-I", str(unzip / "sources"), "-I", str(fmi_headers_dir()),
                    *[str(unzip / "sources" / f) for f in files], "-o", str(target), "-lm"],
                   check=True, capture_output=True, text=True)
    after = simulate_fmu(str(unzip), **run)
    for n in before.dtype.names:
        np.testing.assert_array_equal(after[n], before[n])


@needs_gcc
def test_compiler_time_limit_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("fmpy")
    from test_fmu_runtime import oscillator_description, source

    from bondgraph.export import build_fmu

    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("BONDGRAPH_CC_TIMEOUT", "0.001")
    with pytest.raises(ExportError, match=r"did not finish compiling \S+\.c \([\d,]+ lines\) within .*"
                                          r"BONDGRAPH_CC_TIMEOUT"):
        build_fmu(source("oscillator.c"), oscillator_description(), tmp_path / "osc.fmu")
    monkeypatch.setenv("BONDGRAPH_CC_TIMEOUT", "soon")
    with pytest.raises(ExportError, match="BONDGRAPH_CC_TIMEOUT must be a number"):
        build_fmu(source("oscillator.c"), oscillator_description(), tmp_path / "osc.fmu")
    assert not (tmp_path / "osc.fmu").exists()


@needs_gcc
@pytest.mark.parametrize("solver", [0, 2])
def test_co_simulation_steps_past_communication_points(tmp_path_factory, solver):
    """fmi2DoStep goes on from its own point while the input stays, restarts on the change of F at t = 1 s:
    the oscillator (m q'' + c q' + k q = F) against its analytic solution, with far fewer internal steps
    than output points."""
    pytest.importorskip("fmpy")
    from fmpy import simulate_fmu
    from test_fmu_runtime import oscillator_description, oscillator_exact, source, step_input

    from bondgraph.export import build_fmu

    path = tmp_path_factory.getbasetemp() / "osc_past.fmu"
    if not path.exists():
        build_fmu(source("oscillator.c"), oscillator_description(), path, fmi_type="cs")
    h, rtol = 1e-3, 1e-9
    res = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=3.0, output_interval=h, input=step_input(),
                       output=["position", "_n_steps"], start_values={"_solver": solver, "_rtol": rtol,
                                                                        "_atol": 1e-12})
    t = res["time"]
    before = t <= 1.0
    q1, v1 = oscillator_exact(1.0)
    exact = np.where(before, oscillator_exact(t)[0],
                     oscillator_exact(t - 1.0, q0=float(q1), v0=float(v1), force=2.0)[0])
    assert len(t) == 3001
    # the input is held at 0 up to the communication point t = 1 and is 2 after it
    assert np.max(np.abs(res["position"] - exact)) < 100 * rtol  # seen: 7e-10 (dopri5), 1.4e-9 (DOP853)
    assert int(res["_n_steps"][-1]) < 3000 // 3  # seen: 193 and 30 internal steps for 3000 points

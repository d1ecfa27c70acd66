"""Split C (chunk functions, several translation units) against the unsplit C: the same numbers.

Big programs are cut into chunk functions that pass the values crossing a cut
through ``work``, flat linear blocks form their Newton matrix with loops over
tear positions, and the chunks are compiled as separate translation units and
linked into one library (``bondgraph.codegen.c``, "splitting").  None of this
may change a number: every operation is the same IEEE operation on the same
operands in the same order, so the results are compared bitwise
(``assert_array_equal``), which is stricter than the 1e-14 relative the issue
asks for.  ``$BONDGRAPH_C_CHUNK`` forces a tiny chunk size so that these small
models take the split path; ``BONDGRAPH_C_CHUNK=0`` turns splitting off.

Models (from ``test_c_backend``): a resistive algebraic loop (``bridge``), a
nonlinear loop (``nonlinear_bridge``: the robust Newton, warm-started from
``work``), derivative causality (``two_inertias``), a state-dependent mass
matrix (``pendulum2``), an explicit circuit (``rlc``); and the 4-joint finger
as an FMU.
"""
from __future__ import annotations

import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_c_backend import MODELS, defaults, random_points  # noqa: E402

from bondgraph.codegen import c as cmod  # noqa: E402
from bondgraph.codegen.c import compile_c_model, generate_c, split_units  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

_SYSTEMS: dict = {}


def system_of(name):
    if name not in _SYSTEMS:
        _SYSTEMS[name] = MODELS[name]()
    return _SYSTEMS[name]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))


def build(system, monkeypatch, chunk: int, **kw):
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", str(chunk))
    try:
        return compile_c_model(system, **kw)
    finally:
        monkeypatch.delenv("BONDGRAPH_C_CHUNK")


def test_the_split_path_is_taken(monkeypatch):
    system = system_of("pendulum2")
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "0")
    plain = generate_c(system, jacobian=True)
    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "3")  # (copies write no line: the outputs are a few lines)
    split = generate_c(system, jacobian=True)
    assert len(split_units(plain)) == 1 and "bg__derivatives_0" not in plain
    units = split_units(split)
    assert len(units) >= 3  # the main unit and at least two of chunk functions
    for name in ("derivatives", "outputs", "jacobian"):
        assert f"bg__{name}_1(" in split
    assert "for (int q_ = " in split or "G[" in split  # the flat Newton matrix
    # every unit is complete C on its own: the prelude, then its functions
    for unit in units[1:]:
        assert unit.startswith(units[0][:200]) and "bg_nx" not in unit


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("chunk", [3, 25])
def test_split_equals_unsplit_bitwise(name, chunk, monkeypatch):
    system = system_of(name)
    plain = build(system, monkeypatch, 0, jacobian=True)
    split = build(system, monkeypatch, chunk, jacobian=True)
    assert len(split_units(plain.source)) == 1
    if chunk == 3:
        assert len(split_units(split.source)) > 1
    for t, x, u, p in random_points(system, n=4, seed=7):
        # nonlinear blocks warm-start from their last solution in work: both
        # libraries see the same sequence of calls, so the same warm starts
        np.testing.assert_array_equal(split.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(split.outputs(t, x, u, p), plain.outputs(t, x, u, p))
        for a, b in zip(split.jacobian(t, x, u, p), plain.jacobian(t, x, u, p)):
            np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(11)
    u0, p0 = defaults(system)
    X = rng.normal(size=(6, len(system.states)))
    U = u0 + rng.normal(size=(6, len(u0)))
    T = rng.uniform(0, 1, 6)
    np.testing.assert_array_equal(split.derivatives_batch(T, X, U, p0), plain.derivatives_batch(T, X, U, p0))


def test_split_finite_difference_jacobian_and_defaults(monkeypatch):
    """The default build (no symbolic Jacobian: bg_jacobian by central differences) split too."""
    system = system_of("nonlinear_bridge")
    plain = build(system, monkeypatch, 0, jacobian=False)
    split = build(system, monkeypatch, 4, jacobian=False)
    assert len(split_units(split.source)) > 1
    for t, x, u, p in random_points(system, n=3, seed=5):
        np.testing.assert_array_equal(split.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        for a, b in zip(split.jacobian(t, x, u, p), plain.jacobian(t, x, u, p)):
            np.testing.assert_array_equal(a, b)


def test_split_reports_a_singular_loop_like_unsplit(monkeypatch):
    from test_c_backend import two_inertias

    from bondgraph.errors import SimulationError

    two = two_inertias(J1=-4.0, J2=1.0, n=2.0)
    u, p = defaults(two)
    messages = []
    for chunk in (0, 3):
        with pytest.raises(SimulationError, match="singular") as err:
            build(two, monkeypatch, chunk).derivatives(0.0, two.initial_state(), u, p)
        messages.append(str(err.value))
    assert messages[0] == messages[1]


def test_split_of_a_serial_chain_with_loops_over_tears(monkeypatch):
    """Three identical 3D links: one linear block of 3 tears, its Newton matrix written with loops."""
    sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
    from bench_scale import build_chain

    from bondgraph.equations import compile_model

    system = compile_model(build_chain(3))
    plain = build(system, monkeypatch, 0)
    split = build(system, monkeypatch, 50)
    assert "for (int q_ = " in split.source
    for t, x, u, p in random_points(system, n=3, seed=2):
        np.testing.assert_array_equal(split.derivatives(t, x, u, p), plain.derivatives(t, x, u, p))
        np.testing.assert_array_equal(split.outputs(t, x, u, p), plain.outputs(t, x, u, p))


def test_bad_chunk_setting_is_an_error(monkeypatch):
    from bondgraph.errors import SimulationError

    monkeypatch.setenv("BONDGRAPH_C_CHUNK", "many")
    with pytest.raises(SimulationError, match="BONDGRAPH_C_CHUNK"):
        generate_c(system_of("rlc"))


def test_parallel_jobs_setting(monkeypatch):
    monkeypatch.setenv("BONDGRAPH_C_JOBS", "3")
    assert cmod._jobs() == 3
    monkeypatch.setenv("BONDGRAPH_C_JOBS", "")
    assert cmod._jobs() >= 1


@pytest.mark.slow  # two FMU builds and four simulations: about 15 s CPU
def test_split_fmu_validates_and_matches_the_unsplit_fmu(monkeypatch, tmp_path):
    """The finger exported with the split: fmpy validates it, and Co-Simulation gives the unsplit FMU's numbers
    and matches ``simulate`` to the export tests' tolerance."""
    fmpy = pytest.importorskip("fmpy")
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu
    from test_fmu_export import CS_TIGHT_TOL, FINGER_TORQUES, T_FINGER, TIGHT_CS, finger_system, input_array, \
        max_rel_error

    from bondgraph.export import export_fmu
    from bondgraph.simulate import SolverOptions, simulate

    del fmpy
    system = finger_system()
    h = 2e-3
    inputs = {f"tau{i + 1}": v for i, v in enumerate(FINGER_TORQUES)}
    table = input_array(list(inputs), [(0.0, *FINGER_TORQUES), (T_FINGER, *FINGER_TORQUES)])
    names = system.output_names
    results = {}
    for chunk in (0, 25):
        monkeypatch.setenv("BONDGRAPH_C_CHUNK", str(chunk))
        path = export_fmu(system, tmp_path / f"finger_{chunk}.fmu")
        with zipfile.ZipFile(path) as zf:  # a split model C is model.c, model_1.c, ...
            model_c = [n for n in zf.namelist() if n.startswith("sources/model")]
        assert (len(model_c) > 1) == (chunk > 0)
        assert validate_fmu(str(path)) == []
        results[chunk] = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=T_FINGER, output_interval=h,
                                      input=table, output=names, start_values=TIGHT_CS)
    monkeypatch.delenv("BONDGRAPH_C_CHUNK")
    for n in names:
        np.testing.assert_array_equal(results[25][n], results[0][n])
    ref = simulate(system, T_FINGER, step=h, inputs=inputs,
                   options=SolverOptions(method="DOP853", rtol=1e-11, atol=1e-13), backend="numpy")
    assert max_rel_error(results[25], ref, names) < CS_TIGHT_TOL

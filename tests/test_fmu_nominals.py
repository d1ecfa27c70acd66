"""State nominals of an FMU estimated on the FMU's own model C (issue 9).

The export used to linearise the model for its nominals with the NumPy
backend, whose generation (sympy printing and Python ``compile``) cost 2 s
CPU for ``robots/mobile_manipulator.bg`` and 7.5 s for ``robots/assistant.bg``
(docs/benchmarks.md, "FMU export: state nominals").
:func:`export_fmu` now compiles the model C it ships, through the object
cache, and linearises that library; the FMU build then reuses the objects.

* Reference: :func:`state_nominals` with its default, the NumPy backend (the
  code path of before).  Both evaluate the same equations, so central
  differences of the two agree up to the rounding of the derivatives divided
  by the step (1e-6): every nominal must agree to 1e-9 relative on the DC
  motor (seen: equal to the last bit) and on two RC stages driven by an
  input, the first C nonlinear (``e = q/C1 + K3 q^3``: at q = 0 the central
  difference of q^3 is h^2, so a different step, say 1e-3, changes its
  nominal by 3 %; seen: equal to the last bit).  The nominals compared are
  not the cap of 1 (which would hide any difference).
* Without a compiler the C model is ``None`` and the NumPy backend is used.
* An export says "estimating state nominals", writes the reference nominals
  into ``modelDescription.xml`` (to 1e-9) and compiles the model units once:
  the FMU build reuses the objects of the estimate.
"""
from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from bondgraph.codegen.c import _count_statements, generate_c
from bondgraph.equations import compile_model
from bondgraph.export.system import _fmu_c_model, _parameter_values, state_nominals
from bondgraph.lang import load_model, load_model_text

REPO = Path(__file__).resolve().parents[1]
MOTOR = REPO / "robots" / "dc_motor.bg"
AGREE = 1e-9  # relative, C versus NumPy central differences (see the module docstring)

RC = """\
model RcStages "two RC stages driven by a voltage input, the first C nonlinear" {
    param K3 = 1e7
    param R1 = 2
    param R2 = 5
    param C1 = 3e-3
    param C2 = 5e-4
    input u [V] = 0.5
    Se src = u
    1 j1
    0 n1
    1 j2
    R r1 = R1
    C c1 { e = q/C1 + K3*q^3 }
    R r2 = R2
    C c2 = C2
    src -> j1
    j1 -> r1
    j1 -> n1
    n1 -> c1
    n1 -> j2
    j2 -> r2
    j2 -> c2
    output v2 = effort(c2)
}
"""

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed for the C model")


def _rc_system():
    return compile_model(load_model_text(RC))


def _both(system):
    values = _parameter_values(system, None)
    x0 = system.initial_state(values)
    reference = state_nominals(system, x0, values)
    model = _fmu_c_model(system, generate_c(system, jacobian=False), _count_statements(system))
    assert model is not None and model.backend == "c"
    return reference, state_nominals(system, x0, values, model=model)


@needs_gcc
@pytest.mark.parametrize("which", ["motor", "rc"])
def test_c_model_gives_the_numpy_nominals(which):
    system = compile_model(load_model(MOTOR)) if which == "motor" else _rc_system()
    reference, c = _both(system)
    assert len(c) == len(reference) == len(system.states)
    informative = [k for k, v in enumerate(reference) if v < 0.5]
    assert informative, reference  # some nominal below the cap: the comparison can see a difference
    for k, name in enumerate(system.state_names):
        assert c[k] == pytest.approx(reference[k], rel=AGREE, abs=0.0), (name, c[k], reference[k])


def test_without_a_compiler_the_numpy_backend_is_used(monkeypatch):
    system = _rc_system()
    values = _parameter_values(system, None)
    x0 = system.initial_state(values)
    reference = state_nominals(system, x0, values)
    monkeypatch.setattr(shutil, "which", lambda _name: None)
    calls = []

    def factory():
        calls.append(1)
        return _fmu_c_model(system, "int never_compiled;\n", 0)

    assert state_nominals(system, x0, values, model=factory) == reference
    assert calls == [1]


@needs_gcc
def test_export_estimates_on_the_fmu_model_and_reuses_its_objects(tmp_path):
    pytest.importorskip("fmpy")
    from bondgraph import cache
    from bondgraph.export import export_fmu

    folder, _why = cache.cache_folder()
    if folder is None:
        pytest.skip("no cache folder: the objects cannot be reused")
    system = _rc_system()
    values = _parameter_values(system, None)
    reference = state_nominals(system, system.initial_state(values), values)
    said: list[str] = []
    path = export_fmu(system, tmp_path / "rc.fmu", progress=said.append)
    assert any(m.startswith("estimating state nominals") for m in said), said
    build = next(k for k, m in enumerate(said) if m.startswith("compiling ") and " with " in m)
    assert not any(m.startswith("compiled model") for m in said[build:]), said[build:]
    with zipfile.ZipFile(path) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    nominal = {}
    for sv in root.iter("ScalarVariable"):
        real = sv.find("Real")
        if sv.get("name") in system.state_names and real is not None:
            nominal[sv.get("name")] = float(real.get("nominal", "1"))
    for k, name in enumerate(system.state_names):
        assert nominal[name] == pytest.approx(reference[k], rel=AGREE, abs=0.0), name

"""Hardening of the FMU runtime and of what reaches modelDescription.xml.

Issue 12.9: a serialized FMU state with a valid header but a damaged body
must be refused (size, checksum, finite and valid values) and the instance
must stay usable; ``fmi2SetContinuousStates`` and ``fmi2SetReal`` refuse
NaN/Inf and change nothing; a state of another FMU is refused.
Issue 12.4 (XML part): names and doc strings reach the XML escaped, with
control characters removed.  Issue 8.7: nominals in the XML and the
runtime, doc strings as descriptions, units as the model declares them (FMU
unit definitions, ``bondgraph equations`` text and LaTeX).

The runtime tests use the hand-written damped oscillator
(tests/fmu_models/oscillator.c, m = 1, k = 10, c = 0.5, x(0) = 1) and call
the FMI functions through FMPy's low-level classes.  Expected values are
analytic (the oscillator's derivatives) or the FMU's own state before the
refused call (nothing may change).
"""
from __future__ import annotations

import ctypes
import math
import shutil
import struct
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import read_model_description  # noqa: E402
from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.validation import validate_model_description  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_fmu_runtime import (  # noqa: E402
    initialized,
    open_fmu,
    oscillator_description,
    source,
    vr_of,
)

from bondgraph.errors import ExportError  # noqa: E402
from bondgraph.export import build_fmu, fmu_description, render_model_description  # noqa: E402

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is needed to build FMUs")

# layout of a serialized state (docs/fmu.md, "FMU state")
HEAD_WORDS = 4  # magic, GUID hash, number of doubles, checksum
SCALARS = ("t", "rtol", "atol", "max_step", "h", "solver", "mode", "n_steps",
           "stop_defined", "stop_time", "last_time")
FNV_OFFSET, FNV_PRIME, MASK = 1469598103934665603, 1099511628211, (1 << 64) - 1


def fnv1a(data: bytes, h: int = FNV_OFFSET) -> int:
    for b in data:
        h = ((h ^ b) * FNV_PRIME) & MASK
    return h


def checksum(guid: str, body: bytes) -> int:
    """The documented checksum: FNV-1a 64 over the body, seeded with the GUID's FNV-1a."""
    return fnv1a(body, FNV_OFFSET ^ fnv1a(guid.encode()))


def forge(blob: bytes, guid: str, **scalars: float) -> bytes:
    """``blob`` with some scalars replaced and a correct checksum (a well-formed lie)."""
    head = list(struct.unpack("<4Q", blob[:32]))
    body = bytearray(blob[32:])
    for name, value in scalars.items():
        struct.pack_into("<d", body, 8 * SCALARS.index(name), value)
    head[3] = checksum(guid, bytes(body))
    return struct.pack("<4Q", *head) + bytes(body)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fmu_hardening")


@pytest.fixture(scope="module")
def osc_fmu(workdir) -> Path:
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    return build_fmu(source("oscillator.c"), oscillator_description(), workdir / "oscillator.fmu")


@pytest.fixture(scope="module")
def other_fmu(workdir) -> Path:
    """The same model C under another name: another GUID, the same state size."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    return build_fmu(source("oscillator.c"), oscillator_description(model_name="oscillator_b"),
                     workdir / "oscillator_b.fmu", fmi_type="cs")


def stepped(slave, n: int = 5, h: float = 0.01) -> float:
    t = 0.0
    for _ in range(n):
        slave.doStep(t, h)
        t += h
    return t


def osc_derivatives(p: float, q: float, force: float = 0.0, m=1.0, k=10.0, c=0.5):
    """der(mass.p), der(spring.q) of the oscillator (analytic)."""
    v = p / m
    return [force - k * q - c * v, v]


# ---------------------------------------------------------------------------
# serialized states (issue 12.9)
# ---------------------------------------------------------------------------

@needs_gcc
def test_corrupt_body_is_refused_and_the_instance_stays_usable(osc_fmu, tmp_path):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    vr_x = [vr_of(md, "mass.p"), vr_of(md, "spring.q")]
    try:
        initialized(slave)
        t = stepped(slave)
        blob = slave.serializeFMUstate(slave.getFMUstate())
        body0 = len(blob) - 8 * (len(SCALARS) + 2 + 1 + 3)  # 2 states, 1 input, 3 parameters
        before = slave.getReal(vr_x)
        # one byte of the body: the FMI state ("mode") word, the case that bricked the instance
        bad = bytearray(blob)
        bad[body0 + 8 * SCALARS.index("mode") + 6] ^= 0x5A
        messages.clear()
        with pytest.raises(FMICallException):
            slave.deSerializeFMUstate(bytes(bad))
        assert any("checksum" in m for _s, _c, m in messages), messages
        assert slave.getReal(vr_x) == before  # nothing changed
        slave.doStep(t, 0.01)  # still usable without a reset
        slave.reset()
        initialized(slave)
        slave.doStep(0.0, 0.01)
        assert slave.getReal(vr_x) != before
    finally:
        slave.terminate()
        slave.freeInstance()


@needs_gcc
def test_every_single_byte_corruption_is_refused(osc_fmu, tmp_path):
    slave, _messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        initialized(slave)
        stepped(slave)
        state = slave.getFMUstate()
        blob = slave.serializeFMUstate(state)
        refused = 0
        for i in range(len(blob)):
            bad = bytearray(blob)
            bad[i] ^= 0x01
            try:
                slave.deSerializeFMUstate(bytes(bad))
            except FMICallException:
                refused += 1
        assert refused == len(blob)
        # the undamaged blob still restores, and the restored instance steps on
        restored = slave.deSerializeFMUstate(blob)
        slave.setFMUstate(restored)
        slave.doStep(0.05, 0.01)
        slave.freeFMUstate(restored)
        slave.freeFMUstate(state)
    finally:
        slave.terminate()
        slave.freeInstance()


@needs_gcc
@pytest.mark.parametrize("field,value,why", [
    ("mode", 3.0, "FMI state"),            # not one FMI state (two bits)
    ("mode", 8.0, "FMI state"),            # Continuous-Time Mode: not a Co-Simulation state
    ("t", math.nan, "non-finite"),
    ("rtol", -1.0, "tolerance"),
    ("solver", 7.0, "solver"),
    ("n_steps", 2.5, "step counter"),
])
def test_well_formed_but_invalid_values_are_refused(osc_fmu, tmp_path, field, value, why):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        initialized(slave)
        t = stepped(slave)
        blob = slave.serializeFMUstate(slave.getFMUstate())
        # the documented layout, and our own implementation of the checksum
        assert len(blob) == 8 * HEAD_WORDS + 8 * (len(SCALARS) + 2 + 1 + 3)
        assert struct.unpack("<Q", blob[24:32])[0] == checksum(md.guid, blob[32:])
        messages.clear()
        with pytest.raises(FMICallException):
            slave.deSerializeFMUstate(forge(blob, md.guid, **{field: value}))
        assert any(why in m for _s, _c, m in messages), messages
        slave.doStep(t, 0.01)
    finally:
        slave.terminate()
        slave.freeInstance()


@needs_gcc
def test_a_state_of_another_fmu_is_refused(osc_fmu, other_fmu, tmp_path):
    a, _ma, md_a = open_fmu(osc_fmu, tmp_path, "cs")
    b, messages, md_b = open_fmu(other_fmu, tmp_path, "cs")
    assert md_a.guid != md_b.guid
    try:
        initialized(a)
        initialized(b)
        blob = a.serializeFMUstate(a.getFMUstate())
        size = ctypes.c_size_t()
        b.fmi2SerializedFMUstateSize(b.component, None, ctypes.byref(size))
        assert size.value == len(blob)  # same size: only the GUID tells them apart
        with pytest.raises(FMICallException):
            b.deSerializeFMUstate(blob)
        assert any("not a serialized state of this FMU" in m for _s, _c, m in messages)
        b.doStep(0.0, 0.01)
    finally:
        for s in (a, b):
            s.terminate()
            s.freeInstance()


@needs_gcc
def test_reset_recovers_from_any_state(osc_fmu, tmp_path):
    """A state that could still slip through (an in-memory snapshot overwritten by
    the importer) must not make fmi2Reset fail."""
    slave, _messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    try:
        initialized(slave)
        state = slave.getFMUstate()
        # the importer scribbles over the in-memory snapshot: Set refuses it
        raw = ctypes.cast(state, ctypes.POINTER(ctypes.c_double))
        raw[3 + SCALARS.index("mode")] = 12345.0
        with pytest.raises(FMICallException):
            slave.setFMUstate(state)
        slave.doStep(0.0, 0.01)
        slave.reset()
        initialized(slave)
        slave.doStep(0.0, 0.01)
        slave.freeFMUstate(state)
    finally:
        slave.terminate()
        slave.freeInstance()


# ---------------------------------------------------------------------------
# non-finite values (issue 12.9)
# ---------------------------------------------------------------------------

@needs_gcc
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_set_continuous_states_refuses_non_finite_values(osc_fmu, tmp_path, bad):
    model, messages, md = open_fmu(osc_fmu, tmp_path, "me")
    try:
        initialized(model)
        model.enterContinuousTimeMode()
        x = (ctypes.c_double * 2)()
        model.getContinuousStates(x, 2)
        before = list(x)
        messages.clear()
        with pytest.raises(FMICallException):
            model.setContinuousStates((ctypes.c_double * 2)(0.3, bad), 2)
        assert any("not finite" in m for _s, _c, m in messages), messages
        model.getContinuousStates(x, 2)
        assert list(x) == before
        # normal use continues: derivatives at a new finite state are the analytic ones
        model.setContinuousStates((ctypes.c_double * 2)(0.3, -0.2), 2)
        dx = (ctypes.c_double * 2)()
        model.getDerivatives(dx, 2)
        assert list(dx) == pytest.approx(osc_derivatives(0.3, -0.2), rel=1e-14)
        model.setTime(0.1)
        model.completedIntegratorStep()
    finally:
        model.terminate()
        model.freeInstance()


@needs_gcc
@pytest.mark.parametrize("name", ["spring.C", "F", "mass.p", "_rtol"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_set_real_refuses_non_finite_values(osc_fmu, tmp_path, name, bad):
    slave, messages, md = open_fmu(osc_fmu, tmp_path, "cs")
    vr = vr_of(md, name)
    try:
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        before = slave.getReal([vr])
        with pytest.raises(FMICallException):
            slave.setReal([vr], [bad])
        assert slave.getReal([vr]) == before
        slave.exitInitializationMode()
        slave.doStep(0.0, 0.01)
        y = slave.getReal([vr_of(md, "position")])[0]
        assert math.isfinite(y)
    finally:
        slave.terminate()
        slave.freeInstance()


# ---------------------------------------------------------------------------
# nominals (issue 8.7)
# ---------------------------------------------------------------------------

@needs_gcc
def test_nominals_in_the_xml_are_what_the_runtime_returns(workdir, tmp_path):
    desc = oscillator_description(model_name="oscillator_nominal")
    desc.states[0].nominal, desc.states[1].nominal = 2.5e-4, 0.125
    path = build_fmu(source("oscillator.c"), desc, workdir / "oscillator_nominal.fmu", fmi_type="me")
    md = read_model_description(str(path))
    nominal_xml = {v.name: float(v.nominal) for v in md.modelVariables if v.nominal is not None}
    assert nominal_xml["mass.p"] == 2.5e-4 and nominal_xml["spring.q"] == 0.125
    model, _m, _md = open_fmu(path, tmp_path, "me")
    try:
        initialized(model)
        out = (ctypes.c_double * 2)()
        model.getNominalsOfContinuousStates(out, 2)
        assert list(out) == [2.5e-4, 0.125]
    finally:
        model.terminate()
        model.freeInstance()


def test_invalid_nominals_are_export_errors():
    for bad in (0.0, -1.0, math.nan, math.inf):
        desc = oscillator_description(guid="{x}")
        desc.states[0].nominal = bad
        with pytest.raises(ExportError, match="nominal"):
            render_model_description(desc)


# ---------------------------------------------------------------------------
# XML: escaping and control characters (issue 12.4, XML part)
# ---------------------------------------------------------------------------

HOSTILE = 'a & b <c> "d" \'e\' ]]> &amp; <!-- x --> \x00\x01\x07\x1b[31m\x7f\x85 tab\tnew\nline\r end'
HOSTILE_CLEAN = 'a & b <c> "d" \'e\' ]]> &amp; <!-- x --> [31m tab new line end'


def hostile_system():
    from bondgraph.equations import compile_model
    from bondgraph.model import Model

    m = Model("hostile")
    m.doc = HOSTILE
    R = m.parameter("R", 2.0, "Ohm", doc=HOSTILE)
    C = m.parameter("C", 0.5, "F", doc="capacitance " + HOSTILE)
    u = m.input("u", 1.0, "V", doc=HOSTILE)
    j = m.junction1("j")
    m.bond(m.Se("src", u), j)
    m.bond(j, m.R("res", R))
    m.bond(j, m.C("cap", C))
    m.output("i", m.flow(j), "A", doc=HOSTILE)
    return compile_model(m)


def test_hostile_doc_strings_reach_the_xml_escaped(tmp_path):
    system = hostile_system()
    desc = fmu_description(system)
    desc.guid = "{00000000-0000-0000-0000-000000000000}"
    xml = render_model_description(desc)
    for ch in "\x00\x01\x07\x1b\x7f\x85\t\r":
        assert ch not in xml
    root = ET.fromstring(xml)  # well-formed
    assert root.get("description") == HOSTILE_CLEAN
    descs = {v.get("name"): v.get("description") for v in root.iter("ScalarVariable")}
    assert descs["R"] == HOSTILE_CLEAN
    assert descs["C"] == "capacitance " + HOSTILE_CLEAN
    assert descs["u"] == HOSTILE_CLEAN
    assert descs["i"] == HOSTILE_CLEAN
    assert descs["cap.q"].endswith("capacitance " + HOSTILE_CLEAN)
    (tmp_path / "modelDescription.xml").write_text(xml, encoding="utf-8")
    md = read_model_description(str(tmp_path / "modelDescription.xml"))
    assert validate_model_description(md) == []
    assert {v.name: v.description for v in md.modelVariables}["R"] == HOSTILE_CLEAN


def test_long_doc_strings_are_capped():
    system = hostile_system()
    system.model.parameters["R"].doc = "x" * 100_000
    desc = fmu_description(system)
    desc.guid = "{g}"
    root = ET.fromstring(render_model_description(desc))
    r = next(v for v in root.iter("ScalarVariable") if v.get("name") == "R")
    assert len(r.get("description")) <= 1000


@pytest.mark.parametrize("name", ['a"b', "a<b", "a&b", "a\x00b", "a\nb"])
def test_hostile_variable_names_are_refused(name):
    desc = oscillator_description(guid="{g}")
    desc.parameters[0].name = name
    with pytest.raises(ExportError):
        render_model_description(desc)


def test_c_header_strings_cannot_escape_their_literal():
    from bondgraph.export.fmu import render_config_header

    desc = oscillator_description(guid='{??/" injected */ ??=}', model_name="osc */ int evil; /*")
    text = render_config_header(desc)
    guid_line = next(line for line in text.splitlines() if line.startswith("#define BG_FMU_GUID"))
    assert guid_line == r'#define BG_FMU_GUID "{\?\?/\" injected */ \?\?=}"'
    head = text.split("*/", 1)[0]
    assert "int evil" in head  # the name stays inside the first comment


# ---------------------------------------------------------------------------
# units as the model declares them: `bondgraph equations` text and LaTeX (issue 8.7)
# ---------------------------------------------------------------------------

SPRING = """model Spring "mass on a spring" {
    param k [N/m] = 100 "stiffness"
    param M = 0.5 kg "mass"
    param L [mH] = 3 "a unit with a factor: the value is shown in SI"
    param c = -0.2 N*s/m "negative literal"
    input F [N] = 0 "force"
    1 j : translational
    Se src = F
    I mass = M
    C spring = 1/k
    R damper = -c
    src -> j
    j -> mass
    j -> spring
    j -> damper
    output v [m/s] = flow(j)
}
"""


def _line(text: str, start: str) -> str:
    return next(line.strip() for line in text.splitlines() if line.strip().startswith(start))


def test_equations_show_the_declared_units():
    from bondgraph.equations import compile_model
    from bondgraph.lang import load_model_text
    from bondgraph.report import equations_latex, equations_text

    system = compile_model(load_model_text(SPRING, "spring.bg"))
    text = equations_text(system)
    assert _line(text, "k =") == "k = 100 [N/m]"          # not kg/s^2
    assert _line(text, "M =") == "M = 0.5 [kg]"
    assert _line(text, "L =") == "L = 0.003 [H]"         # declared mH: SI value, SI unit
    assert _line(text, "c =") == "c = -0.2 [N*s/m]"      # not kg/s
    assert _line(text, "F [N]").startswith("F [N]")
    tex = equations_latex(system)
    assert r"\ [\mathrm{N}/\mathrm{m}]" in tex
    assert r"\ [\mathrm{N}\cdot \mathrm{s}/\mathrm{m}]" in tex
    assert "kg/s" not in text and "kg/s" not in tex


def test_dc_motor_equations_show_n_m_per_a_not_wb():
    from bondgraph.equations import compile_model
    from bondgraph.lang import load_model
    from bondgraph.report import equations_latex, equations_text

    system = compile_model(load_model(Path(__file__).resolve().parents[1] / "robots" / "dc_motor.bg"))
    text = equations_text(system)
    assert _line(text, "motor.Km =") == "motor.Km = 0.05 [N*m/A]"
    assert _line(text, "motor.K =") == "motor.K = 50 [N*m]"
    assert _line(text, "B =") == "B = 0.01 [N*m*s]"
    tex = equations_latex(system)
    assert r"\mathrm{N}\cdot \mathrm{m}/\mathrm{A}" in tex


@pytest.mark.parametrize("text", ["N*m/A", "N/m", "N*m*s", "kg*m^2", "m/s^2", "Ohm", "kOhm", "mH",
                                  "µF", "uF", "pF", "Wb", "V/A", "N*s/m", "bar", "hPa", "mm",
                                  "kg*mm^2", "Pa*s", "m^3/s", "W", "J/K", "mol/s", "1/s", "ms"])
def test_fmu_unit_table_agrees_with_the_language(text):
    """The FMU's BaseUnit exponents and factor of every unit the language accepts
    equal the language's own table (an independent implementation)."""
    from bondgraph.export.description import parse_unit as fmu_unit
    from bondgraph.lang.units import BASE, parse_unit as bg_unit

    parsed = fmu_unit(text)
    assert parsed is not None, text
    exps, factor = parsed
    ref = bg_unit(text)
    assert {b: e for b, e in zip(BASE, ref.dim.exps) if e} == {b: e for b, e in exps.items() if b != "rad"}
    assert factor == pytest.approx(ref.factor, rel=1e-15)


@needs_gcc
def test_a_hostile_guid_compiles_to_the_same_string_even_with_trigraphs(workdir, tmp_path):
    """build_fmu checks the GUID compiled into the binary against the description;
    with -trigraphs a '??/' left unescaped would turn into a backslash."""
    guid = '{??/" ??= */ \\ ?? é}'
    desc = oscillator_description(model_name="osc_guid */ ??/", guid=guid)
    path = build_fmu(source("oscillator.c"), desc, workdir / "osc_guid.fmu", fmi_type="cs",
                     extra_cflags=["-trigraphs", "-Werror=trigraphs"])
    slave, _messages, md = open_fmu(path, tmp_path, "cs")
    assert md.guid == guid
    try:
        initialized(slave)
        slave.doStep(0.0, 0.01)
    finally:
        slave.terminate()
        slave.freeInstance()


# ---------------------------------------------------------------------------
# the nominal estimate (analytic references, no compiler)
# ---------------------------------------------------------------------------

def _rl(L: float, R: float, initial: float = 0.0, with_input: bool = True):
    from bondgraph.equations import compile_model
    from bondgraph.model import Model

    m = Model("rl")
    j = m.junction1("j", domain="electrical")
    m.bond(m.Se("src", m.input("U", 0.0, "V") if with_input else 0.0), j)
    m.bond(j, m.R("res", m.parameter("R", R, "Ohm")))
    m.bond(j, m.I("ind", m.parameter("L", L, "H"), initial=initial))
    return compile_model(m)


def _nominals(system):
    from bondgraph.export import state_nominals
    from bondgraph.export.system import _parameter_values

    values = _parameter_values(system, None)
    return state_nominals(system, system.initial_state(values), values)


def test_nominal_is_the_peak_of_the_linear_response_to_a_unit_input():
    """RL circuit, U = 1 V (the input's default 0 replaced by one unit): p = L i,
    i(t) = (U/R)(1 - exp(-R t/L)); the horizon is ten time constants L/R."""
    L, R = 1e-3, 2.0
    assert _nominals(_rl(L, R)) == [pytest.approx(L / R * (1 - math.exp(-10.0)), rel=1e-9)]


def test_nominal_caps_floors_and_initial_values():
    assert _nominals(_rl(5.0, 1.0)) == [1.0]                  # p -> 5: capped at the FMI default
    assert _nominals(_rl(5.0, 1.0, initial=3.0)) == [3.0]     # |x0| wins
    assert _nominals(_rl(2e-3, 1.0, with_input=False)) == [2e-3]  # at rest, undriven: |L| * 1 A


def test_nominal_of_a_slow_state_next_to_a_fast_one():
    """Two separate RL loops, tau = 1 us and 0.5 s: each state gets the peak of its own
    response (a horizon set by the fast loop alone left the slow one at 1e-5 of it)."""
    from bondgraph.equations import compile_model
    from bondgraph.model import Model

    m = Model("two_rl")
    for name, L, R in (("fast", 1e-6, 1.0), ("slow", 0.5, 1.0)):
        j = m.junction1(f"j_{name}", domain="electrical")
        m.bond(m.Se(f"src_{name}", m.input(f"U_{name}", 0.0, "V")), j)
        m.bond(j, m.R(f"R_{name}", R))
        m.bond(j, m.I(f"L_{name}", L))
    nominal = dict(zip(compile_model(m).state_names, _nominals(compile_model(m))))
    # up to ten time constants of the slowest mode: 5 s
    assert nominal["L_slow.p"] == pytest.approx(0.5 * (1 - math.exp(-10.0)), rel=1e-9)
    assert nominal["L_fast.p"] == pytest.approx(1e-6, rel=1e-9)


def test_element_and_parameter_doc_strings_describe_the_states():
    from bondgraph.equations import compile_model
    from bondgraph.lang import load_model_text

    text = """model D "an RLC with doc strings" {
        param L1 = 2 H "coil inductance"
        input u [V] = 0 "drive"
        1 j : electrical
        Se s = u
        R r = 1 Ohm "the resistor"
        C c = 1 F "the capacitor"
        I l = L1
        s -> j
        j -> r
        j -> c
        j -> l
        output i [A] = flow(j) "loop current"
    }"""
    desc = fmu_description(compile_model(load_model_text(text, "d.bg")))
    assert desc.description == "an RLC with doc strings"
    states = {s.name: s.description for s in desc.states}
    assert states == {"c.q": "displacement q of c: the capacitor",   # the element's doc
                      "l.p": "momentum p of l: coil inductance"}     # its parameter's doc
    assert [(v.name, v.description) for v in desc.inputs] == [("u", "drive")]
    assert [(v.name, v.description) for v in desc.outputs] == [("i", "loop current")]
    assert [(v.name, v.description) for v in desc.parameters] == [("L1", "coil inductance")]


def test_a_declared_unit_with_a_factor_is_shown_as_declared():
    """`output v [mm/s] = flow(j)` is the number in mm/s (2 m/s here is 2000), so the
    FMU and the equations say mm/s, and [deg] stays deg (tests/test_output_units.py
    checks the numbers)."""
    from bondgraph.equations import compile_model
    from bondgraph.lang import load_model_text
    from bondgraph.report import equations_text

    text = """model O {
        1 j : translational
        Sf s = 2
        R r = 1
        s -> j
        j -> r
        output v [mm/s] = flow(j)
        output a [deg] = 0.5*flow(j)
        output w [N*m/A] = 2*flow(j)
    }"""
    system = compile_model(load_model_text(text, "o.bg"))
    units = {v.name: v.unit for v in fmu_description(system).outputs}
    assert units == {"v": "mm/s", "a": "deg", "w": "N*m/A"}
    out = equations_text(system)
    assert _line(out, "v [").startswith("v [mm/s] = 1000")

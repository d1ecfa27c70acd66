"""Reports (text, LaTeX, JSON), result plots and bond-graph drawings on models built in code."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from bondgraph.causality import assign_causality
from bondgraph.draw import draw, element_label
from bondgraph.equations import Assign, compile_model
from bondgraph.model import Model
from bondgraph.report import IMPLICIT_NOTE, equations_json, equations_latex, equations_text, summary


def rlc() -> Model:
    m = Model("rlc")
    U = m.input("U", 1.0, unit="V")
    R = m.parameter("R", 2.0, unit="Ohm")
    L = m.parameter("L", 0.5, unit="H")
    C = m.parameter("C", 0.1, unit="F")
    j = m.junction1("j")
    m.bond(m.Se("src", U), j)
    m.bond(j, m.R("R1", R))
    m.bond(j, m.I("L1", L))
    c = m.C("C1", C, initial=0.05)
    m.bond(j, c)
    m.output("vC", m.effort(c), unit="V")
    m.output("i", m.flow(m.element("L1")), unit="A")
    return m


def rigid_masses() -> Model:
    """Two inertias on one 1-junction: one ends in derivative causality (implicit form)."""
    m = Model("two_masses")
    F = m.input("F", 1.0, unit="N")
    j = m.junction1("j")
    m.bond(m.Se("push", F), j)
    m.bond(j, m.I("m1", 2.0))
    m.bond(j, m.I("m2", 3.0))
    m.bond(j, m.R("b", 0.5))
    m.output("v", m.flow(m.element("m1")), unit="m/s")
    return m


def mixed() -> Model:
    """TF, MTF (modulated by a state), a 0-junction and a vector bond."""
    m = Model("mixed")
    k = m.parameter("k", 2.0)
    j1 = m.junction1("j1")
    j0 = m.junction0("j0")
    m.bond(m.Se("F", 1.0), j1)
    m.bond(j1, m.I("mass", 1.0))
    tf = m.TF("kr", k)
    m.bond(j1, tf)
    m.bond(tf, j0)
    spring = m.C("spring", 0.1)
    m.bond(j0, spring)
    m.bond(j0, m.R("d", 1.0))
    jv = m.junction1("jv", dim=2)
    m.bond(m.Se("g", [1, 2], dim=2), jv)
    m.bond(jv, m.I("M", [[1, 0], [0, 2]], dim=2))
    m.bond(jv, m.R("Rv", [[1, 0], [0, 1]], dim=2))
    return m


# ----------------------------------------------------------------- report
def test_text_lists_states_and_every_equation_target():
    system = compile_model(rlc())
    text = equations_text(system)
    for s in system.states:
        assert s.name in text
    assert "initial 0.05" in text  # C1.q initial value
    assert "C.q" in text and "I.p" in text  # state kinds
    for step in system.program:
        assert isinstance(step, Assign)
        assert f"{step.symbol.name} " in text or f"{step.symbol.name}=" in text
    for name in ("U", "R", "L", "C"):
        assert name in text
    assert "vC [V] = C1.e" in text
    assert "explicit ODE" in text


def test_text_program_order():
    system = compile_model(rlc())
    text = equations_text(system)
    body = text.split("equations (causal order):")[1]
    positions = [body.index(f"  {st.symbol.name} ") for st in system.program]
    assert positions == sorted(positions)


def test_implicit_block_is_reported():
    system = compile_model(rigid_masses())
    assert not system.is_explicit
    text = equations_text(system)
    assert IMPLICIT_NOTE in text
    assert "algebraic loop of size" in text
    assert "tears: der(" in text
    assert "derivative causality: I:m2" in text
    data = equations_json(system)
    blocks = [e for e in data["equations"] if e["type"] == "block"]
    assert blocks and blocks[0]["implicit"] and blocks[0]["linear"]
    assert any(t.startswith("der(") for t in blocks[0]["tears"])
    assert data["form"] == "implicit"
    assert data["derivative_causality"] == ["m2"]
    assert summary(system)["algebraic_loops"][0][2] is True


def test_json_is_serialisable_and_complete():
    system = compile_model(rlc())
    data = json.loads(json.dumps(equations_json(system)))
    assert [s["name"] for s in data["states"]] == system.state_names
    assert {s["name"]: s["initial"] for s in data["states"]}["C1.q"] == pytest.approx(0.05)
    assert {s["kind"] for s in data["states"]} == {"C.q", "I.p"}
    assert [p["name"] for p in data["parameters"]] == ["R", "L", "C"]
    assert data["parameters"][0]["unit"] == "Ohm"
    assert [i["name"] for i in data["inputs"]] == ["U"]
    assert [o["name"] for o in data["outputs"]] == ["vC", "i"]
    targets = [e["target"] for e in data["equations"]]
    assert targets == [st.symbol.name for st in system.program]
    assert "der(C1.q)" in targets and "der(L1.p)" in targets


def test_latex_uses_sympy_and_dots_for_derivatives():
    system = compile_model(rlc())
    tex = equations_latex(system)
    assert r"\begin{align*}" in tex and r"\end{align*}" in tex
    assert tex.count(r"\begin{align*}") == tex.count(r"\end{align*}")
    assert r"\dot{{q}_{\mathrm{C1}}}" in tex
    assert r"\frac" in tex  # sympy's latex printed C1.q / C
    doc = equations_latex(system, standalone=True)
    assert doc.startswith(r"\documentclass") and doc.rstrip().endswith(r"\end{document}")
    implicit = equations_latex(compile_model(rigid_masses()))
    assert r"implicit form $M(x)\,\dot{x} = f$" in implicit


# ------------------------------------------------------------------- draw
def _svg_texts(path) -> list[str]:
    root = ET.parse(path).getroot()
    assert root.tag.endswith("svg")
    return root


def test_draw_svg_is_valid(tmp_path):
    out = tmp_path / "rlc.svg"
    fig = draw(rlc(), out)
    assert fig is not None
    assert out.stat().st_size > 1000
    _svg_texts(out)  # parses as XML with an <svg> root


def test_draw_png_and_causal_graph(tmp_path):
    out = tmp_path / "mixed.png"
    cg = assign_causality(mixed())
    draw(cg, out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


def test_draw_rejects_unknown_suffix(tmp_path):
    from bondgraph.errors import BondGraphError

    with pytest.raises(BondGraphError):
        draw(rlc(), tmp_path / "x.bmp")


def slider() -> Model:
    """A joint whose only connection to the mass is a rectangular (non-invertible) TF:
    the joint's 1-junction gets a Karnopp generalised velocity, the mass derivative causality."""
    m = Model("slider")
    j = m.junction1("joint")
    m.bond(m.Se("tau", 1.0), j)
    tf = m.TF("geom", [[2.0], [3.0]])
    m.bond(j, tf)
    jv = m.junction1("vc", dim=2)
    m.bond(tf, jv)
    m.bond(jv, m.I("mass", 1.0, dim=2))
    m.bond(jv, m.Se("g", [0, -9.81], dim=2))
    return m


def test_virtual_velocity_is_reported_and_drawn(tmp_path):
    cg = assign_causality(slider())
    assert [v.element.name for v in cg.virtual] == ["joint.v"]
    assert element_label(cg.virtual[0].element) == "Sf:joint.v\n(gen. velocity)"
    from bondgraph.equations import derive_equations

    system = derive_equations(cg)
    text = equations_text(system)
    assert "generalised velocities/efforts (Karnopp): joint.v" in text
    assert "joint.v  initial 0  (velocity)" in text
    assert IMPLICIT_NOTE in text
    out = tmp_path / "slider.svg"
    draw(cg, out)
    root = ET.parse(out).getroot()
    assert root.tag.endswith("svg") and out.stat().st_size > 1000


def test_element_labels():
    m = mixed()
    params = {p.symbol for p in m.parameters.values()}
    assert element_label(m.element("j0")) == "0"
    assert element_label(m.element("j1")) == "1"
    assert element_label(m.element("kr"), params) == "TF:kr"
    assert element_label(m.element("mass")) == "I:mass"
    assert element_label(m.element("d")) == "R:d"
    q = m.state(m.element("spring"))
    m.TF("mtf", q)
    assert element_label(m.element("mtf"), params) == "MTF:mtf"


# ------------------------------------------------------------------- plot
def test_plot_result_groups_and_saves(tmp_path):
    from bondgraph.simulate import simulate

    system = compile_model(rlc())
    result = simulate(system, 1.0, backend="numpy")
    result.info["units"] = {"vC": "V", "i": "A"}
    out = tmp_path / "rlc.png"
    fig = result.plot(path=out, title="RLC")
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert len(fig.axes) == 2  # one subplot per unit
    assert fig.axes[-1].get_xlabel() == "time [s]"
    labels = {ax.get_ylabel() for ax in fig.axes}
    assert labels == {"[V]", "[A]"}
    line = fig.axes[0].get_lines()[0]
    assert np.allclose(line.get_xdata(), result.time)
    svg = tmp_path / "states.svg"
    fig2 = result.plot(names=system.state_names, path=svg)
    assert len(fig2.axes) == 2 and "<svg" in svg.read_text()


def test_plot_unknown_signal():
    from bondgraph.errors import BondGraphError
    from bondgraph.simulate import simulate

    result = simulate(compile_model(rlc()), 0.1, backend="numpy")
    with pytest.raises(BondGraphError, match="no such signal"):
        result.plot(names=["nope"])


def test_plot_of_a_big_model_shows_its_own_outputs(tmp_path):
    """The default plot keeps the top-level outputs, not those of the library
    components (``cell[2].v``), with legends that fit beside the axes."""
    from bondgraph.lang import load_model
    from bondgraph.simulate import simulate

    src = tmp_path / "cells.bg"
    src.write_text(
        'component Cell {\n    param k = 1\n    C c = 1\n    R r = k\n    1 j\n    j -> c\n    j -> r\n'
        '    port p : electrical = j\n    output v = effort(c)\n    output i = flow(r)\n}\n'
        'model Cells {\n    Se src = 1\n    0 s\n    src -> s\n'
        '    for k in 1..8 {\n        Cell cell[k](k = k)\n        s -> cell[k].p\n    }\n'
        '    output v_src = effort(s)\n    output v1 = cell[1].v\n}\n', encoding="utf-8")
    system = compile_model(load_model(src))
    result = simulate(system, 0.5, backend="numpy")
    assert len(result.output_names) == 18                           # 16 nested + 2 own
    fig = result.plot(path=tmp_path / "cells.png")
    plotted = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
    assert sorted(plotted) == ["v1", "v_src"]
    every = result.plot(names=result.output_names)                  # all, when asked for
    assert len([ln for ax in every.axes for ln in ax.get_lines()]) == len(result.output_names)


def test_default_plot_of_a_small_model_leaves_out_component_outputs_it_repeats(tmp_path):
    """A model with a few outputs of its own and a component's: only its own are plotted by
    default (the DC motor drive's ``i`` was drawn twice, as ``i`` and ``motor.i``); a model
    with none of its own shows the component's."""
    from bondgraph.lang import load_model
    from bondgraph.simulate import simulate

    cell = ('component Cell {\n    C c = 1\n    R r = 1\n    1 j\n    j -> c\n    j -> r\n'
            '    port p : electrical = j\n    output v = effort(c)\n}\n')
    own = tmp_path / "own.bg"
    own.write_text(cell + 'model Own {\n    Se src = 1\n    Cell cell()\n    src -> cell.p\n'
                   '    output v = cell.v\n}\n', encoding="utf-8")
    none = tmp_path / "none.bg"
    none.write_text(cell + 'model None_ {\n    Se src = 1\n    Cell cell()\n    src -> cell.p\n}\n',
                    encoding="utf-8")
    for path, want in ((own, ["v"]), (none, ["cell.v"])):
        result = simulate(compile_model(load_model(path)), 0.2, backend="numpy")
        fig = result.plot(path=tmp_path / (path.stem + ".png"))
        assert sorted(ln.get_label() for ax in fig.axes for ln in ax.get_lines()) == want


def test_many_signals_get_legends_that_stay_inside_the_figure(tmp_path):
    """Five panels of 1-19 signals (the 18-DOF PD robot's outputs by unit): every legend
    is drawn inside the figure, in more columns where a panel is too short for one column.
    Before, each legend took up to 20 rows whatever its panel's height, and the last ones
    ran past the bottom of the figure."""
    from bondgraph.simulate import SimulationResult

    t = np.linspace(0.0, 1.0, 50)
    counts = {"m": 2, "rad": 19, "m/s": 1, "rad/s": 19, "N*m": 18}
    signals, units = {}, {}
    for unit, n in counts.items():
        for k in range(n):
            name = f"{unit.replace('/', '_').replace('*', '')}_{k}"
            signals[name] = np.sin(t * (k + 1))
            units[name] = unit
    result = SimulationResult(t, signals, [], list(signals), {"units": units})
    fig = result.plot(path=tmp_path / "many.png")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    for ax in fig.axes:
        legend = ax.get_legend()
        assert legend is not None
        lb = legend.get_window_extent(renderer)
        assert lb.y0 >= box.y0 - 1 and lb.y1 <= box.y1 + 1, (ax.get_ylabel(), lb, box)
        assert lb.x1 <= box.x1 + 1, (ax.get_ylabel(), lb, box)

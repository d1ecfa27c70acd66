"""Parsing .bg text into the frozen AST."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from bondgraph.lang import ast, grammar_text, parse

BG = Path(__file__).parent / "bg"

EVERY_CONSTRUCT = '''
import DCMotor            # a component library file
data F = "data/finger.json"
let g0 = 9.81 m/s^2

component Link "one link" {
    param m [kg] = 1.5 "mass"
    input tau [N*m] = 0
    let J = [[1, 0, 0],
             [0, 2, 0],   // rows may span lines
             [0, 0, 3]] * 1 kg*m^2
    1 w : rot3
    I body = J init [0, 0, 0]
    C k { e = 2*q^3 }
    MTF r = rotz(theta)
    0 a; 1 b
    w -> body
    port prev : rot3 = w
    a ->| b fixed
    a |-> k
    integrate theta = flow(b) init 90 deg
    output omega = flow(b) "speed"
    for i in 1..len(F.joints) {
        R fr[i] = F.joints[i].mass * g0
    }
}
model Top {
    Link link(m = 2 kg)
}
'''


def test_every_construct_parses():
    mod = parse(EVERY_CONSTRUCT, "all.bg")
    kinds = [type(i).__name__ for i in mod.items]
    assert kinds == ["Import", "Data", "Let", "Component", "Component"]
    link = mod.components["Link"]
    assert link.doc == "one link" and not link.is_model
    assert mod.components["Top"].is_model
    names = [type(s).__name__ for s in link.body]
    for want in ["Param", "Input", "Let", "Decl", "Port", "Connect", "Integrate", "Output", "For"]:
        assert want in names
    param = link.body[0]
    assert param == ast.Param("m", param.unit, param.default, "mass")
    assert param.unit.text == "kg" and param.span.line == 7


def test_nodes_are_frozen_with_spans():
    mod = parse(EVERY_CONSTRUCT, "all.bg")
    link = mod.components["Link"]
    decl = next(s for s in link.body if isinstance(s, ast.Decl) and s.kind == "MTF")
    with pytest.raises(dataclasses.FrozenInstanceError):
        decl.kind = "TF"  # type: ignore[misc]
    assert (decl.span.file, decl.span.line, decl.span.column) == ("all.bg", 15, 5)
    assert isinstance(decl.value, ast.Call) and decl.value.func == "rotz"


def test_arrows_and_causal_strokes():
    mod = parse("model M {\n  a ->| b -> c |-> d fixed\n}\n")
    c = mod.components["M"].body[0]
    assert isinstance(c, ast.Connect)
    assert [r.head for r in c.refs] == ["a", "b", "c", "d"]
    assert [a.stroke for a in c.arrows] == ["head", None, "tail"]
    assert c.fixed


def test_references_with_index_and_ports():
    mod = parse("model M {\n  link[i].next -> joint[i+1].prev\n}\n")
    c = mod.components["M"].body[0]
    assert c.refs[0].head == "link" and c.refs[0].parts[1] == "next"
    assert isinstance(c.refs[1].parts[0], ast.BinOp)


def test_quantities_are_si():
    mod = parse("model M {\n  let a = 0.127 kg*mm^2\n  let b = 21.0 mm\n  let c = 0.3 mH\n}\n")
    vals = [s.expr.value for s in mod.components["M"].body]
    assert vals == pytest.approx([1.27e-7, 0.021, 3e-4])


def test_precedence_and_power():
    mod = parse("model M {\n  let x = -2^2 + 3*4 ** 2 / 2\n}\n")
    e = mod.components["M"].body[0].expr
    assert isinstance(e, ast.BinOp) and e.op == "+"
    assert isinstance(e.left, ast.UnaryOp) and isinstance(e.left.operand, ast.BinOp)
    assert e.left.operand.op == "^"


def test_comments_and_semicolons():
    mod = parse("// head\nmodel M { # c\n  1 j; 0 k // end\n\n  # only a comment\n}\n")
    assert len(mod.components["M"].body) == 2


@pytest.mark.parametrize("path", sorted(BG.glob("*.bg")), ids=lambda p: p.name)
def test_example_files_parse(path):
    assert parse(path.read_text(), str(path)).items


def test_grammar_is_a_shipped_file():
    text = grammar_text()
    assert "connect:" in text and "ARROW" in text
    assert (Path(__file__).parents[1] / "bondgraph" / "grammar" / "bg.lark").is_file()

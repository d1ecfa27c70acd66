"""A catalogue of bad .bg inputs: each reports a message fragment at an exact line:col."""
from __future__ import annotations

import pytest

from bondgraph.errors import BgSyntaxError, BondGraphError, ElaborationError
from bondgraph.lang import load_model_text, parse
from bondgraph.lang.parser import TYPICAL_MISTAKES

# (source, message fragment, line, column, error class)
CATALOGUE = [
    ('model M {\n  a => b\n}',
     "'=>' is not a bond arrow; write '->' (the half-arrow points ", 2, 5, BgSyntaxError),
    ('model M {\n  a - > b\n}',
     "malformed bond arrow; write '->' without spaces", 2, 5, BgSyntaxError),
    ('model M {\n  a --> b\n}',
     "malformed bond arrow; write '->' without spaces", 2, 5, BgSyntaxError),
    ('model M {\n  a <- b\n}',
     "bonds are written tail -> head; '<-' is not supported, swap ", 2, 5, BgSyntaxError),
    ('model M {\n  a > b\n}',
     "unexpected '>'; a bond arrow is written '->'", 2, 5, BgSyntaxError),
    ('model M {\n  param a = 1 "doc\n}',
     'unterminated string (missing closing \'"\')', 2, 15, BgSyntaxError),
    ('model M {\n  a ->\n}',
     'a bond needs an element after the arrow', 2, 7, BgSyntaxError),
    ('model M {\n  R in = 1\n}',
     "'in' is a reserved word and cannot be used as a name", 2, 5, BgSyntaxError),
    ('model M {\n  for i in 1:4 {\n  }\n}',
     "a range is written 'first..last' (both ends included)", 2, 13, BgSyntaxError),
    ('model M {\n  for i 1..4 {\n  }\n}',
     "a loop is written 'for i in 1..n { ... }'", 2, 9, BgSyntaxError),
    ('model M {\n  R r 10\n}',
     "missing '=' before the value", 2, 7, BgSyntaxError),
    ('model M {\n  param k 2\n}',
     "missing '=' before the value", 2, 11, BgSyntaxError),
    ('model M {\n  let x y\n}',
     "missing '=' before 'y'", 2, 9, BgSyntaxError),
    ('model M\n  R r = 1\n}',
     "expected '{' to open the block", 1, 8, BgSyntaxError),
    ('R r = 1\n',
     "only 'import', 'data', 'let', 'component' and 'model' may ap", 1, 1, BgSyntaxError),
    ('model M {\n  R r = 1 C c = 2\n}',
     "unexpected 'c': put each statement on its own line or separa", 2, 13, BgSyntaxError),
    ('model M {\n  let x = 2 *\n}',
     'expected an expression here', 2, 14, BgSyntaxError),
    ('model M {\n  let x = [1, 2, ]\n}',
     'expected an expression here', 2, 18, BgSyntaxError),
    ('model M {\n  R r = 1\n',
     "'{' is never closed (missing '}')", 1, 9, BgSyntaxError),
    ('model M {\n  R r = (1 + 2\n  C c = 1\n}',
     "'(' is never closed (missing ')')", 2, 9, BgSyntaxError),
    ('model M {\n  R r = 2 Ohms\n}',
     "unknown unit 'Ohms' (did you mean 'Ohm'?)", 2, 11, BgSyntaxError),
    ('model M {\n  C c = 3 x\n}',
     "unknown unit 'x' (to multiply, write '*')", 2, 11, BgSyntaxError),
    ('model M {\n  R r = 1\n}\n}',
     "unmatched '}'", 4, 1, BgSyntaxError),
    ('model M {\n  R r = 1 $\n}',
     "unexpected character '$'", 2, 11, BgSyntaxError),
    ('model M {\n  Rx r = 1\n}',
     "unknown element or component 'Rx' (did you mean 'R'?)", 2, 3, ElaborationError),
    ('model M {\n  Motor m\n}',
     "unknown element or component 'Motor'", 2, 3, ElaborationError),
    ('model M {\n  R r = k\n}',
     "undefined name 'k'", 2, 9, ElaborationError),
    ('model M {\n  R r = 1\n  r -> q\n}',
     "undefined name 'q'", 3, 8, ElaborationError),
    ('model M {\n  R r = 1\n  R r = 2\n}',
     "duplicate name 'r' (first defined at m.bg:2:5)", 3, 5, ElaborationError),
    ('model M {\n  param m [kg] = 3 m\n}',
     "unit mismatch: parameter 'm' is declared [kg] but its value ", 2, 18, ElaborationError),
    ('model M {\n  param a = 1 m\n  param b = a + 2 s\n}',
     'unit mismatch: cannot add m and s', 3, 13, ElaborationError),
    ('model M {\n  let x = sin(2 m)\n}',
     'unit mismatch: sin() needs a dimensionless argument, got m', 2, 15, ElaborationError),
    ('model M {\n  R r = foo(1)\n}',
     "unknown function 'foo'", 2, 9, ElaborationError),
    ('model M {\n  R r = sin(1, 2)\n}',
     'sin() takes 1 argument, got 2', 2, 9, ElaborationError),
    ('model M {\n  1 j : [3]\n  R r = 1\n  j -> r\n}',
     "dimension mismatch: 'j' has dimension 3, 'r' has dimension 1", 4, 3, ElaborationError),
    ('model M {\n  0 j : elec\n}',
     "unknown domain 'elec' (known: electrical, rotational, transl", 2, 9, ElaborationError),
    ('model M {\n  C c\n}',
     "C 'c' needs a value (capacitance) or a law", 2, 3, ElaborationError),
    ('model M {\n  TF t\n}',
     "TF 't' needs a value (modulus)", 2, 3, ElaborationError),
    ('model M {\n  1 j = 3\n}',
     'a 1-junction takes no value', 2, 9, ElaborationError),
    ('model M {\n  R r { q = f }\n}',
     'an R law is written { e = <expression of f> or f = <expressi', 2, 9, ElaborationError),
    ('model M {\n  let v = [1, 2, 3]\n  let x = v[4]\n}',
     'index 4 out of range 1..3', 3, 13, ElaborationError),
    ('model M {\n  let A = [[1, 2], [3, 4]]\n  let x = A * [1, 2, 3]\n}',
     'shape mismatch: cannot multiply 2x2 by 3x1', 3, 11, ElaborationError),
    ('model M {\n  let x = 1 / 0\n}',
     'division by zero', 2, 11, ElaborationError),
    ('model M {\n  for i in 1..3.5 {\n  }\n}',
     'expected an integer, got 3.50000000000000', 2, 15, ElaborationError),
    ('model M {\n  R r = 1\n  output y = flow(r) + r\n}',
     "'r' is an element, instance or port, not a value; read its s", 3, 24, ElaborationError),
    ('component A {\n  1 j\n  port p : electrical = j\n}\ncomponent B {\n  1 j\n  port q : rotational = j\n}\nmodel M {\n  A a\n  B b\n  a.p -> b.q\n}',
     "domain mismatch: 'a.p' is electrical but 'b.q' is rotational", 12, 3, ElaborationError),
    ('component A {\n  1 j\n  port p : rot3 = j\n}\nmodel M {\n  A a\n  R r = 1\n  a.p -> r\n}',
     "dimension mismatch: 'a.p' has dimension 3, 'r' has dimension", 8, 3, ElaborationError),
    ('component A {\n  param k = 1\n  R r = k\n  port p : electrical = r\n}\nmodel M {\n  A a(kk = 2)\n}',
     "component 'A' has no parameter or input 'kk' (did you mean '", 7, 7, ElaborationError),
    ('component A {\n  param k [Ohm] = 1\n  R r = k\n  port p : electrical = r\n}\nmodel M {\n  A a(k = 2 V)\n}',
     "unit mismatch: parameter 'k' is declared [Ohm] but its value", 7, 7, ElaborationError),
    ('component A {\n  1 j\n  R r = 1\n  j -> r\n  port p : electrical = j\n}\nmodel M {\n  A a\n  R s = 1\n  a.r -> s\n}',
     "'r' is inside 'a'; bond one of its ports (ports: p)", 10, 3, ElaborationError),
    ('component A {\n  A inner\n}\nmodel M {\n  A a\n}',
     "component 'A' instantiates itself (recursion: M -> A -> A)", 2, 3, ElaborationError),
    ('import NoSuchThing\nmodel M {\n}',
     "cannot find 'NoSuchThing.bg' to import", 1, 1, ElaborationError),
    ('model M {\n  R r = 1\n  1 j\n  j -> r\n  j -> r\n}',
     "all ports of R 'r' are already connected", 5, 3, ElaborationError),
    ('model M {\n  Se s = 1\n  s -> s\n}',
     "cannot bond 's' to itself", 3, 3, ElaborationError),
    ('model M {\n  for i in 1..2 {\n    R r[i] = 1\n  }\n  1 j\n  j -> r[3]\n}',
     "undefined name 'r[3]' (did you mean 'r[2]'?)", 6, 8, ElaborationError),
    ('model M {\n  param p = 1\n  for i in 1..p+1 {\n    param q = 2\n  }\n}',
     "declare parameters outside 'for' loops", 4, 5, ElaborationError),
    ('data D = "nope.json"\nmodel M {\n}',
     "cannot find data file 'nope.json'", 1, 1, ElaborationError),
    ('model M {\n  Se s = 1\n  1 j\n  s -> j fixed\n}',
     "'fixed' needs a causal stroke: write '->|' or '|->'", 4, 3, ElaborationError),
    ('model M {\n  R r = 2 ^ 1000\n}',
     'exponent too large (at most 64)', 2, 13, ElaborationError),
    ('model M {\n  let x = [1, [2, 3]]\n}',
     'mixing numbers and vectors in one vector', 2, 11, ElaborationError),
]


@pytest.mark.parametrize("source, fragment, line, column, cls", CATALOGUE)
def test_catalogue(source, fragment, line, column, cls):
    with pytest.raises(cls) as info:
        load_model_text(source, "m.bg")
    err = info.value
    assert isinstance(err, BondGraphError)
    first = err.diagnostics[0]
    assert fragment in first.message
    assert (first.span.line, first.span.column) == (line, column)
    text = str(err)
    assert text.startswith(f"m.bg:{line}:{column}: error: ")
    # the source line and a caret are shown
    assert "^" in text.splitlines()[2]


def test_catalogue_is_large():
    assert len(CATALOGUE) >= 40


@pytest.mark.parametrize("mistake", TYPICAL_MISTAKES, ids=lambda m: m.name)
def test_each_typical_mistake_has_a_working_example(mistake):
    assert mistake.examples, f"rule {mistake.name} has no example"
    for ex in mistake.examples:
        with pytest.raises(BgSyntaxError) as info:
            parse(ex, "t.bg")
        msgs = [d.message for d in info.value.diagnostics]
        assert any(m.startswith(_rule_message_prefix(mistake, ex)) for m in msgs), msgs


def _rule_message_prefix(mistake, example):
    # messages may embed the offending token; compare up to the first quote
    from bondgraph.lang import parser as P
    from lark.exceptions import UnexpectedInput
    try:
        P._parser().parse(example)
    except UnexpectedInput as e:
        ctx, _, _ = P._error_ctx(e, example)
        return mistake.message(ctx)
    return "<parses>"


def test_all_problems_reported_at_once():
    src = "model M {\n  R r = k1\n  C c = k2\n  Foo f\n  param m [kg] = 2 m\n}"
    with pytest.raises(ElaborationError) as info:
        load_model_text(src, "m.bg")
    msgs = [d.message for d in info.value.diagnostics]
    assert len(msgs) == 4, msgs
    assert [d.span.line for d in info.value.diagnostics] == [2, 3, 4, 5]


def test_several_syntax_errors_at_once():
    src = "model M {\n  R r 10\n  C c 1\n  a => b\n}"
    with pytest.raises(BgSyntaxError) as info:
        parse(src, "m.bg")
    assert [d.span.line for d in info.value.diagnostics] == [2, 3, 4]


def test_rendering_has_caret_under_token():
    with pytest.raises(BgSyntaxError) as info:
        parse("model M {\n  R r = 2 Ohms\n}", "m.bg")
    lines = str(info.value).splitlines()
    assert lines[0] == "m.bg:2:11: error: unknown unit 'Ohms' (did you mean 'Ohm'?)"
    assert lines[1].strip() == "R r = 2 Ohms"
    assert lines[2].index("^") == lines[1].index("Ohms")
    assert lines[2].count("^") == 4


"""Property-based tests: random and mutated .bg text never raises anything but
the project's own errors (BondGraphError subclasses) from parse + elaborate."""
from __future__ import annotations

import re
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bondgraph.errors import BondGraphError
from bondgraph.lang import load_model_text, parse

BG = Path(__file__).parent / "bg"
EXAMPLES = [p.read_text() for p in sorted(BG.glob("*.bg"))]
# the finger example needs the library folder on the path: keep its data path working
FILENAME = str(BG / "fuzz.bg")

TOKENS = ["model", "component", "param", "input", "let", "port", "integrate", "output", "for",
          "in", "init", "fixed", "import", "data", "->", "->|", "|->", "{", "}", "(", ")", "[", "]",
          "=", ",", ";", "\n", ":", "..", ".", "+", "-", "*", "/", "^", "**", "@", "0", "1", "2.5",
          "1e400", "mm", "kg*mm^2", "deg", "Ohm", "x", "j", "R", "C", "I", "Se", "Sf", "TF", "GY",
          "MTF", "flow", "effort", "state", "sin", "len", "skew", "rotz", '"s"', "#", "//", "t",
          "electrical", "rot3", "0 / 0", "[1,2,3]"]

settings.register_profile("lang", deadline=None, max_examples=150,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("lang")


def _run(text: str) -> None:
    try:
        load_model_text(text, FILENAME)
    except BondGraphError as e:
        # errors render without crashing and point somewhere sensible
        str(e)
        for d in e.diagnostics:
            assert d.message
            if d.span is not None:
                assert d.span.line >= 1 and d.span.column >= 1


@st.composite
def mutated(draw):
    src = draw(st.sampled_from(EXAMPLES))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "insert", "swap", "dup", "token"]))
        if not src:
            break
        i = draw(st.integers(0, len(src) - 1))
        if op == "delete":
            j = min(len(src), i + draw(st.integers(1, 8)))
            src = src[:i] + src[j:]
        elif op == "insert":
            src = src[:i] + draw(st.sampled_from(TOKENS + list("{}()[]=;#\"'$|<>!\\"))) + src[i:]
        elif op == "swap" and i + 1 < len(src):
            src = src[:i] + src[i + 1] + src[i] + src[i + 2:]
        elif op == "dup":
            j = min(len(src), i + draw(st.integers(1, 30)))
            src = src[:j] + src[i:j] + src[j:]
        else:
            toks = list(re.finditer(r"\w+|->\|?|\|->|\S", src))
            if toks:
                m = toks[draw(st.integers(0, len(toks) - 1))]
                src = src[:m.start()] + draw(st.sampled_from(TOKENS)) + src[m.end():]
    return src


@given(mutated())
def test_mutated_examples_raise_only_project_errors(text):
    _run(text)


@given(st.lists(st.sampled_from(TOKENS), max_size=40).map(" ".join))
def test_random_token_soup(text):
    _run(text)


@given(st.text(max_size=200))
def test_random_text(text):
    _run(text)


@given(st.lists(st.sampled_from(TOKENS), max_size=25).map(" ".join))
def test_random_statements_inside_a_model(body):
    _run("model M {\n  1 j\n  R r = 1\n  " + body + "\n}\n")


def test_deep_nesting_is_an_error_not_a_crash():
    _run("model M {\n  let x = " + "(" * 3000 + "1" + ")" * 3000 + "\n}\n")
    _run("model M {\n  let x = " + "-" * 3000 + "1\n}\n")


def test_examples_still_valid():
    for text in EXAMPLES:
        parse(text, FILENAME)

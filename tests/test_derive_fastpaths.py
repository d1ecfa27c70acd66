"""The derivation's direct constructions of sympy products and sums (issue 9, time to equations).

``bondgraph.equations._mul`` and ``_add`` skip ``Mul.flatten`` /
``Add.flatten`` for the shapes that dominate the equations of a bond graph
(``Float * Symbol`` products and sums of monomials in distinct symbols),
because sympy rebuilds every ``Float * x`` through a fresh Float whose first
assumption query costs about 0.2 ms.  They must build exactly what sympy
builds: these tests compare them with ``a * b`` and ``sp.Add(*terms)``
structurally (``==``, ``srepr``, ``str``, argument order, hash) on random
terms of every shape they accept and of shapes they must hand back to sympy
(repeated symbols, zero, infinite and unit coefficients, numbers, Adds,
functions, non-commutative symbols).  The matrix helpers the model builders
use (``_matmul``, ``_scale``, ``_neg``) are compared entry by entry with
sympy's Matrix product, scalar product and negation the same way, and
``_xreplace`` (the .bg front end's signal substitution) with ``xreplace``.
"""
from __future__ import annotations

import random

import pytest
import sympy as sp

from bondgraph.equations import _add, _matmul, _mul, _neg, _scale, _xreplace


def _same(a, b) -> None:
    assert a == b
    assert sp.srepr(a) == sp.srepr(b)
    assert str(a) == str(b)
    assert a.args == b.args
    assert hash(a) == hash(b)


SYMS = [sp.Symbol(n, real=True) for n in ("x", "y", "z", "link1.w[0]", "link10.w[2]", "der(p)", "dot(q)")]
PLAIN = [sp.Symbol("u"), sp.Symbol("v", positive=True)]
NC = sp.Symbol("A", commutative=False)


def _coeff(rng: random.Random):
    return rng.choice([
        sp.Float(rng.uniform(-10, 10)), sp.Float(rng.choice([1.0, -1.0, 0.5, 1e-300, -1e300])),
        sp.Integer(rng.choice([-1, 2, -3])), sp.Rational(rng.choice([1, -1, 3]), rng.choice([2, 7])),
        sp.Float(0.0), sp.Integer(0), sp.S.One, sp.oo, sp.zoo, sp.Float("inf"), sp.Float("-inf"),
    ])


def _monomial(rng: random.Random, pool):
    k = rng.choice([1, 1, 1, 2, 3])
    syms = rng.sample(pool, k)
    c = _coeff(rng) if rng.random() < 0.7 else sp.S.One
    return sp.Mul(c, *syms)


@pytest.mark.parametrize("seed", range(4))
def test_mul_matches_sympy(seed):
    rng = random.Random(seed)
    factors = SYMS + PLAIN + [sp.cos(SYMS[0]), SYMS[0] + SYMS[1], SYMS[1] ** 2, NC]
    for _ in range(400):
        a = rng.choice([_coeff(rng), rng.choice(factors), _monomial(rng, SYMS)])
        b = rng.choice([_coeff(rng), rng.choice(factors), _monomial(rng, SYMS)])
        _same(_mul(a, b), a * b)


@pytest.mark.parametrize("seed", range(4))
def test_add_matches_sympy(seed):
    rng = random.Random(100 + seed)
    extra = [sp.Float(2.5), sp.Integer(3), sp.cos(SYMS[2]), SYMS[0] + SYMS[3], sp.S.Zero, NC, 2 * NC]
    for _ in range(400):
        pool = SYMS + PLAIN
        n = rng.randint(0, 6)
        terms = [_monomial(rng, pool) for _ in range(n)]
        if rng.random() < 0.2 and terms:       # a repeated monomial: terms combine
            terms.append(rng.choice(terms) * rng.choice([1, -1, 2]))
        if rng.random() < 0.2:
            terms.append(rng.choice(extra))
        rng.shuffle(terms)
        _same(_add(list(terms)), sp.Add(*terms))


def test_fast_paths_taken():
    """The shapes the fast paths exist for give sympy's result without Mul.flatten."""
    x, y = SYMS[:2]
    c = sp.Float(0.125)
    p = _mul(c, x)
    assert p.args[0] is c and p.args[1] is x  # built directly: sympy would hold a copy of c
    s = _add([_mul(sp.Float(-2.0), y), p, -x * y])
    _same(s, sp.Add(sp.Float(-2.0) * y, c * x, -x * y))


def _entry(rng: random.Random):
    r = rng.random()
    if r < 0.2:
        return rng.choice([sp.S.Zero, sp.Float(0.0)])
    if r < 0.4:
        return sp.Float(rng.uniform(-3, 3))
    if r < 0.5:
        return sp.Float(rng.choice([1.0, -1.0, 0.5]))
    if r < 0.85:
        return _monomial(rng, SYMS)
    return rng.choice([sp.cos(SYMS[0]), SYMS[1] + SYMS[2], sp.Integer(2), sp.Rational(1, 3)])


def _matrix(rng: random.Random, rows: int, cols: int):
    return sp.Matrix(rows, cols, [_entry(rng) for _ in range(rows * cols)])


def _same_matrix(A, B) -> None:
    assert type(A) is type(B) and A.shape == B.shape
    for a, b in zip(A, B):
        _same(a, b)


@pytest.mark.parametrize("seed", range(3))
def test_matrix_helpers_match_sympy(seed):
    rng = random.Random(200 + seed)
    for _ in range(60):
        n, k, m = rng.choice([(3, 3, 1), (3, 3, 3), (1, 3, 1), (2, 1, 2)])
        A, B = _matrix(rng, n, k), _matrix(rng, k, m)
        _same_matrix(_matmul(A, B), A * B)
        c = rng.choice([sp.Float(rng.uniform(-2, 2)), sp.Float(1e-200), sp.Integer(-1), sp.Rational(3, 2),
                        rng.uniform(-2, 2)])
        _same_matrix(_scale(c, A), c * A)
        P = A * B  # sums of monomials
        for e in list(A) + list(P):
            _same(_neg(e), -e)
    # products that cancel or underflow are stored as sympy stores them (S.Zero)
    x = SYMS[0]
    A = sp.Matrix([[sp.Float(1.0) * x, sp.Float(-1.0) * x]])
    B = sp.Matrix([[sp.Integer(1)], [sp.Integer(1)]])
    _same_matrix(_matmul(A, B), A * B)
    A = sp.Matrix([[sp.Float(1e-300) * x, sp.Float(0.0)]])
    _same_matrix(_scale(sp.Float(1e-300), A), sp.Float(1e-300) * A)


@pytest.mark.parametrize("seed", range(3))
def test_xreplace_matches_sympy(seed):
    rng = random.Random(300 + seed)
    ph = [sp.Symbol(f"\u27eaph{k}\u27eb", real=True) for k in range(4)]
    pool = SYMS[:4] + ph
    targets = SYMS + [sp.Float(2.5), sp.Integer(-1), SYMS[0] + SYMS[1], sp.cos(SYMS[2]), 2 * SYMS[3]]
    for _ in range(150):
        rule = {p: rng.choice(targets) for p in ph if rng.random() < 0.8}
        terms = [_monomial(rng, pool) for _ in range(rng.randint(1, 4))]
        e = rng.choice([
            sp.Add(*terms), sp.Mul(*terms[:2]), sp.cos(terms[0]) * terms[-1], terms[0] ** 2 + terms[-1],
            sp.Piecewise((terms[0], sp.Gt(terms[-1], 0)), (terms[0] * 2, True)),
        ])
        _same(_xreplace(e, rule), e.xreplace(rule))
        M = _matrix(rng, 3, 3).xreplace({SYMS[0]: ph[0], SYMS[1]: ph[1]})
        _same_matrix(_xreplace(M, rule), M.xreplace(rule))

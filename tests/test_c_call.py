"""One call of the C backend from Python (issue 9): the extension of bondgraph.codegen.pycall and ctypes.

Reference: the bare ctypes call of ``bg_derivatives`` / ``bg_outputs`` on a
second ``CModel`` of the same library, loaded by hand and called in the same
sequence (the work array carries the warm starts of nonlinear loops, so the
histories must match).  Every comparison is bitwise (``tobytes``): both
wrappers must call the same C function on the same values.
"""
import shutil

import numpy as np
import pytest
import sympy as sp

from bondgraph import cache
from bondgraph.codegen import pycall
from bondgraph.codegen.c import CModel, compile_c_model
from bondgraph.equations import compile_model
from bondgraph.errors import SimulationError
from bondgraph.model import Model

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BONDGRAPH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bg-cache"))
    monkeypatch.setenv("BONDGRAPH_CACHE", str(tmp_path_factory.getbasetemp() / "bg-cache"))
    monkeypatch.delenv("BONDGRAPH_PYCALL", raising=False)


def series_rlc():
    m = Model("rlc_call")
    R, L, C = m.parameter("R", 2.0), m.parameter("L", 0.5), m.parameter("C", 0.1)
    j = m.junction1("j")
    m.bond(m.Se("src", m.input("U", 1.0) + sp.sin(m.t)), j)
    m.bond(j, m.R("Rr", R))
    m.bond(j, m.I("Li", L))
    m.bond(j, m.C("Cc", C))
    m.output("i", m.flow(m.element("Li")))
    m.output("vc", m.effort(m.element("Cc")))
    return compile_model(m)


def cubic_loop():
    """Two resistors in a loop, one cubic: a nonlinear algebraic block (warm starts in ``work``)."""
    m = Model("cubic_call")
    R1, R2 = m.parameter("R1", 1.0), m.parameter("R2", 2.0)
    j0, j1 = m.junction0("a"), m.junction1("s")
    m.bond(m.Se("src", m.input("U", 2.0)), j1)
    m.bond(j1, m.I("L", 0.1))
    m.bond(j1, m.R("Rs", R1))
    m.bond(j1, j0)
    m.bond(j0, m.C("C", 0.2))
    jr = m.junction1("r")
    m.bond(j0, jr)
    m.bond(jr, m.R("Rc", law=lambda f: R2 * (f ** 3 + f)))
    m.bond(jr, m.R("Rl", R1))
    m.output("vc", m.effort(m.element("C")))
    return compile_model(m)


_SYSTEMS: dict = {}


def system_of(name):
    if name not in _SYSTEMS:
        _SYSTEMS[name] = {"rlc": series_rlc, "cubic": cubic_loop}[name]()
    return _SYSTEMS[name]


def extension_or_skip():
    mod = pycall.module(build=True)
    if mod is None:
        pytest.skip(f"extension unavailable: {pycall._state['failed']}")
    return mod


def models(system):
    """(with the extension, ctypes only, reference for the bare call): three loads of one library."""
    fast = compile_c_model(system)
    ctypes_only = CModel(system, fast.library, fast.source)
    ctypes_only._fast, ctypes_only._fast_wanted = None, False
    bare = CModel(system, fast.library, fast.source)
    bare._fast, bare._fast_wanted = None, False
    return fast, ctypes_only, bare


def bare_call(ref, which, t, x, u, p):
    ref._x[:], ref._u[:], ref._p[:] = x, u, p
    fn, out, res = (ref._der_fn, ref._dp, ref._dx) if which == "der" else (ref._out_fn, ref._yp, ref._y)
    rc = fn(t, ref._xp, ref._up, ref._pp, out, ref._wp)
    assert rc == 0
    return res.copy()


def points(system, n, seed):
    rng = np.random.default_rng(seed)
    nx, nu, npar = len(system.states), len(system.inputs), len(system.parameters)
    p0 = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    for _ in range(n):
        yield (float(rng.uniform(-1, 1)), rng.uniform(-2, 2, nx), rng.uniform(-2, 2, nu),
               p0 * rng.uniform(0.5, 1.5, npar))


# ------------------------------------------------------------ equality
@pytest.mark.parametrize("name", ["rlc", "cubic"])
def test_wrappers_equal_the_bare_call_bitwise(name):
    extension_or_skip()
    system = system_of(name)
    if name == "cubic":
        assert any(not b.linear for b in system.blocks)  # warm starts are in the work array
    fast, slow, bare = models(system)
    assert fast._fast is not None
    for t, x, u, p in points(system, 40, seed=3):
        want = bare_call(bare, "der", t, x, u, p)
        for m in (fast, slow):
            got = m.derivatives(t, x, u, p)
            assert got.tobytes() == want.tobytes() and got.dtype == np.float64 and got.shape == want.shape
        want = bare_call(bare, "out", t, x, u, p)
        for m in (fast, slow):
            assert m.outputs(t, x, u, p).tobytes() == want.tobytes()


def test_results_are_fresh_arrays():
    extension_or_skip()
    system = system_of("rlc")
    fast, _, _ = models(system)
    (t, x, u, p), (t2, x2, u2, p2) = points(system, 2, seed=5)
    a = fast.derivatives(t, x, u, p)
    keep = a.copy()
    b = fast.derivatives(t2, x2, u2, p2)
    assert a.tobytes() == keep.tobytes() and not np.shares_memory(a, b)
    a[:] = 7.0  # the caller owns its result
    assert fast.derivatives(t2, x2, u2, p2).tobytes() == b.tobytes()


def test_inputs_mutated_in_place_are_honoured():
    """The same x, u, p objects, changed in place between calls (an identity cache would fail this)."""
    extension_or_skip()
    system = system_of("rlc")
    fast, slow, bare = models(system)
    t, x, u, p = next(points(system, 1, seed=7))
    for m in (fast, slow):
        xs, us, ps = x.copy(), u.copy(), p.copy()
        prev = m.derivatives(t, xs, us, ps)
        for change in (lambda: ps.__setitem__(0, ps[0] * 1.5), lambda: xs.__setitem__(0, xs[0] + 0.25),
                       lambda: us.__setitem__(0, us[0] - 0.5), lambda: ps.__imul__(0.75)):
            change()
            got = m.derivatives(t, xs, us, ps)
            assert got.tobytes() == bare_call(bare, "der", t, xs, us, ps).tobytes()
            assert got.tobytes() != prev.tobytes()
            prev = got
            assert m.outputs(t, xs, us, ps).tobytes() == bare_call(bare, "out", t, xs, us, ps).tobytes()


def test_other_argument_kinds_take_the_ctypes_path_with_the_same_bits():
    """Lists, other dtypes, strided and read-only views, integer and NumPy times."""
    extension_or_skip()
    system = system_of("cubic")
    fast, _, bare = models(system)
    t, x, u, p = next(points(system, 1, seed=11))
    calls = []
    real = fast._der_fn
    fast._der_fn = lambda *a: calls.append(1) or real(*a)
    grid = np.zeros((len(x), 3))
    grid[:, 1] = x
    ro = x.copy()
    ro.flags.writeable = False
    cases = [((t, x, u, p), False), ((np.float64(t), x, u, p), False), ((t, ro, u, p), False),
             ((1, x, u, p), False), ((t, list(x), u, p), True), ((t, x.astype(np.float32), u, p), True),
             ((t, grid[:, 1], u, p), True), ((t, x, tuple(u), p), True), ((True, x, u, p), True),
             ((t, x.astype(x.dtype.newbyteorder()), u, p), True)]
    for args, through_ctypes in cases:
        n = len(calls)
        got = fast.derivatives(*args)
        assert (len(calls) > n) == through_ctypes, args
        tt = float(args[0])
        xx = np.asarray(args[1], dtype=float)
        assert got.tobytes() == bare_call(bare, "der", tt, xx, u, p).tobytes(), args


# ------------------------------------------------------------- errors
@pytest.mark.parametrize("path", ["extension", "ctypes"])
def test_wrong_lengths_give_a_clear_error(path):
    if path == "extension":
        extension_or_skip()
    system = system_of("rlc")  # 2 states, 1 input, 3 parameters
    fast, slow, _ = models(system)
    m = fast if path == "extension" else slow
    t, x, u, p = next(points(system, 1, seed=13))
    bad = [((t, x[:1], u, p), "x must have 2 values"), ((t, np.r_[x, 1.0], u, p), "x must have 2 values"),
           ((t, 0.5, u, p), "x must have 2 values"),            # a number is not broadcast
           ((t, np.array([0.5]), u, p), "x must have 2 values"),  # nor is a length-1 vector
           ((t, x, np.zeros(2), p), "u must have 1 values"), ((t, x, u, p[:2]), "p must have 3 values"),
           ((t, x, u, [1.0]), "p must have 3 values")]
    for args, msg in bad:
        for f in (m.derivatives, m.outputs):
            with pytest.raises(ValueError, match=msg):
                f(*args)
    # a number for the single input is its one value
    assert m.derivatives(t, x, float(u[0]), p).tobytes() == m.derivatives(t, x, u, p).tobytes()


def test_failures_raise_the_same_simulation_error_on_both_paths():
    extension_or_skip()
    system = system_of("rlc")
    fast, slow, _ = models(system)
    p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
    p[system.parameter_names.index("L")] = 0.0
    args = (0.25, np.array([1.0, 0.0]), np.array([1.0]), p)
    msgs = []
    for m in (fast, slow):
        with pytest.raises(SimulationError, match="non-finite derivative of .* at t=0.25") as e:
            m.derivatives(*args)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1]
    # and the model still works afterwards
    ok = (0.25, np.array([1.0, 0.0]), np.array([1.0]), np.array([2.0, 0.5, 0.1]))
    assert fast.derivatives(*ok).tobytes() == slow.derivatives(*ok).tobytes()


# ---------------------------------------------------- extension or not
def test_the_extension_is_used_when_available():
    extension_or_skip()
    system = system_of("rlc")
    m = compile_c_model(system)
    assert m._fast is not None
    t, x, u, p = next(points(system, 1, seed=17))
    want = m.derivatives(t, x, u, p)

    def no_ctypes(*a):
        raise AssertionError("ctypes called")

    m._der_fn = m._out_fn = no_ctypes
    assert m.derivatives(t, x, u, p).tobytes() == want.tobytes()
    m.outputs(t, x, u, p)


def test_switched_off_or_unavailable_the_ctypes_path_is_used(monkeypatch):
    system = system_of("rlc")
    t, x, u, p = next(points(system, 1, seed=19))
    monkeypatch.setenv("BONDGRAPH_PYCALL", "0")
    off = compile_c_model(system)
    assert off._fast is None and not off._fast_wanted
    want = off.derivatives(t, x, u, p)
    monkeypatch.delenv("BONDGRAPH_PYCALL")
    # no Python.h / NumPy headers (and nothing loaded yet): silently ctypes
    monkeypatch.setitem(pycall._state, "module", None)
    monkeypatch.setattr(pycall, "_command", lambda: None)
    none = compile_c_model(system)
    assert none._fast is None
    assert none.derivatives(t, x, u, p).tobytes() == want.tobytes()
    for _ in range(3):
        none._want_fast()  # even past the threshold
    assert none._fast is None


def test_switches_to_the_extension_after_enough_ctypes_calls(monkeypatch):
    extension_or_skip()
    system = system_of("rlc")
    real = pycall.caller_for
    monkeypatch.setattr(pycall, "caller_for", lambda model, build=False: real(model, build) if build else None)
    monkeypatch.setattr(pycall, "BUILD_AFTER", 3)
    monkeypatch.setitem(pycall._state, "calls", 0)
    m = compile_c_model(system)
    assert m._fast is None and m._fast_wanted
    t, x, u, p = next(points(system, 1, seed=23))
    first = [m.derivatives(t, x, u, p) for _ in range(3)]
    assert m._fast is not None and not m._fast_wanted
    assert all(f.tobytes() == m.derivatives(t, x, u, p).tobytes() for f in first)


def test_the_extension_is_built_signed_into_the_cache_folder(tmp_path):
    cmd = pycall._command()
    if cmd is None:
        pytest.skip("no Python.h or NumPy headers")
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    so = pycall._key_path(cmd, folder)
    assert so.name.startswith("pycall-") and so.suffix == ".ext"
    pycall._build(cmd, so)
    assert cache.verify_file(so)
    names = sorted(q.name for q in folder.iterdir())
    assert names == sorted([so.name, so.name + ".hmac", "key"]), names  # no build folder left behind
    # another source or compiler command is another file (no stale module)
    assert pycall._key_path(cmd + ["-g"], folder) != so
    data = bytearray(so.read_bytes())
    data[len(data) // 2] ^= 0xFF
    so.write_bytes(bytes(data))
    assert not cache.verify_file(so)  # a damaged copy is never imported


def test_batch_pointers_from_the_extension_give_the_same_bits():
    extension_or_skip()
    system = system_of("rlc")  # linear: no warm starts, each row is one bare call
    fast, slow, bare = models(system)
    assert fast._addr is pycall.addr_function() is not pycall._ctypes_addr
    pts = list(points(system, 6, seed=29))
    t, _, u, p = pts[0]
    X = np.array([q[1] for q in pts])
    want = np.array([bare_call(bare, "der", t, x, u, p) for x in X])
    for m in (fast, slow):
        for tt in (t, np.float64(t), np.full(len(X), t)):
            assert m.derivatives_batch(tt, X, u, p).tobytes() == want.tobytes()
    assert fast.derivatives_batch(t, X[:0], u, p).shape == (0, len(system.states))


def test_jacobian_is_the_same_with_and_without_the_extension():
    extension_or_skip()
    system = system_of("rlc")
    fast = compile_c_model(system, jacobian=True)
    slow = CModel(system, fast.library, fast.source)
    slow._fast, slow._fast_wanted, slow._addr = None, False, pycall._ctypes_addr
    assert fast._addr is not slow._addr
    for t, x, u, p in points(system, 3, seed=31):
        for a, b in zip(fast.jacobian(t, x, u, p), slow.jacobian(t, x, u, p)):
            assert a.tobytes() == b.tobytes() and a.shape == b.shape

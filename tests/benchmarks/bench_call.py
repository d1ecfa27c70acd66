"""Call overhead of the C backend from Python (issue 9): one ``CModel.derivatives`` call.

Run:  python tests/benchmarks/bench_call.py [FILE.bg ...] [--repeat R]

For each model (default: robots/dc_motor.bg, robots/finger.bg,
robots/mobile_manipulator.bg) it prints the best mean time per call, over
``R`` interleaved batches of about 2 ms each, of

* ``old``: the wrapper as it was before issue 9's call work (copy x, u, p
  into the loaded buffers, the ctypes call with ``argtypes``, copy dx out),
  kept here as a local function;
* ``der``: ``CModel.derivatives(t, x, u, p)`` as it is now (``out``: ``outputs``,
  ``old_out``: the old ``outputs``);
* ``der_ctypes``: the same with the extension module switched off (the
  ctypes fallback);
* ``bare``: the ctypes call of ``bg_derivatives`` on the loaded buffers (no
  copies);
* ``empty``: an empty C function of the same signature, called the same way
  as ``bare`` (the cost of a ctypes call alone);
* with ``pinocchio`` importable (not a project dependency): its ABA on the
  model's tree from ``bondgraph export-urdf`` (as ``bench_scale.py`` does;
  the mobile robots get a planar root and free wheels there).

All cases alternate, so every ratio sees the same load.  The results of the
old and new wrappers are checked to be bitwise equal first.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

DEFAULT = ["robots/dc_motor.bg", "robots/finger.bg", "robots/mobile_manipulator.bg"]


def interleaved(cases: dict, target: float = 2e-3, repeat: int = 200) -> dict:
    calls = {}
    for name, (f, args) in cases.items():
        f(*args)
        t0 = time.perf_counter()
        for _ in range(10):
            f(*args)
        calls[name] = max(1, int(target / max((time.perf_counter() - t0) / 10, 1e-9)))
    best = dict.fromkeys(cases, np.inf)
    for _ in range(repeat):
        for name, (f, args) in cases.items():
            k = calls[name]
            t0 = time.perf_counter()
            for _ in range(k):
                f(*args)
            best[name] = min(best[name], (time.perf_counter() - t0) / k)
    return best


def empty_function():
    """An empty C function with bg_derivatives' signature, with the same argtypes."""
    folder = Path(tempfile.mkdtemp(prefix="bench-call-"))
    src = folder / "empty.c"
    src.write_text("int bg_empty(double t, double *x, double *u, double *p, double *o, double *w)"
                   " { (void)t; (void)x; (void)u; (void)p; (void)o; (void)w; return 0; }\n")
    so = folder / "empty.so"
    subprocess.run([os.environ.get("BONDGRAPH_CC", "cc"), "-shared", "-fPIC", "-O2", "-o", str(so), str(src)],
                   check=True, timeout=120)
    f = ctypes.CDLL(str(so)).bg_empty
    f.argtypes = [ctypes.c_double] + [ctypes.c_void_p] * 5
    f.restype = ctypes.c_int
    return f


def old_wrappers(cm):
    """The wrapper of before issue 9's call work, on the model's own buffers."""
    def load(x, u, p):
        cm._x[:] = x
        cm._u[:] = u
        cm._p[:] = p

    def derivatives(t, x, u, p):
        load(x, u, p)
        rc = cm._der_fn(t, cm._xp, cm._up, cm._pp, cm._dp, cm._wp)
        if rc:
            cm._raise(rc, t)
        return cm._dx.copy()

    def outputs(t, x, u, p):
        load(x, u, p)
        rc = cm._out_fn(t, cm._xp, cm._up, cm._pp, cm._yp, cm._wp)
        if rc:
            cm._raise(rc, t)
        return cm._y.copy()

    return derivatives, outputs


def aba_case(cases: dict, path: Path, rng) -> str | None:
    """Add pinocchio's ABA on the model's tree (``bondgraph export-urdf``) when ``pinocchio`` imports."""
    try:
        import pinocchio as pin
    except ImportError:
        return None
    try:
        import bondgraph
        from bondgraph.export.urdf import render_urdf, urdf_tree

        pm = pin.buildModelFromXML(render_urdf(urdf_tree(bondgraph.load_model(path))))
    except Exception as exc:  # noqa: BLE001 (no ABA figure for this model, say why)
        return f"no pinocchio model from its URDF: {type(exc).__name__}: {str(exc).splitlines()[0][:150]}"
    q = pin.integrate(pm, pin.neutral(pm), rng.uniform(-1, 1, pm.nv))
    v, tau = (rng.uniform(-1, 1, pm.nv) for _ in range(2))
    cases["aba"] = (pin.aba, (pm, pm.createData(), q, v, tau))
    return f"pinocchio {pin.__version__}, nq = {pm.nq}, nv = {pm.nv}"


def main() -> None:
    import bondgraph
    from bondgraph.codegen import pycall
    from bondgraph.codegen.c import compile_c_model

    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="*", default=DEFAULT)
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    empty = empty_function()
    ext = pycall.module(build=True)
    print(f"extension: {'loaded' if ext is not None else 'unavailable: ' + str(pycall._state['failed'])}")
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, load average "
          + " ".join(f"{v:.2f}" for v in os.getloadavg()))
    print(f"{'model':32s} {'nx':>3s} {'old':>7s} {'der':>7s} {'ctypes':>7s} {'bare':>7s} {'empty':>7s}"
          f" {'old_out':>7s} {'out':>7s}  old/der  (us per call)")
    for path in args.files:
        system = bondgraph.compile_model(bondgraph.load_model(ROOT / path))
        cm = compile_c_model(system)
        fallback = compile_c_model(system)
        fallback._fast, fallback._fast_wanted = None, False  # the ctypes path only
        rng = np.random.default_rng(1)
        x = system.initial_state() + rng.uniform(-0.3, 0.3, len(system.states))
        u = np.array([i[2] for i in system.inputs], dtype=float) + 1e-3
        p = np.array([v for _, _, v, _ in system.parameters], dtype=float)
        old_der, old_out = old_wrappers(fallback)
        for _ in range(5):
            xr = x + rng.uniform(-0.1, 0.1, len(x))
            a, b, c = old_der(0.3, xr, u, p), cm.derivatives(0.3, xr, u, p), fallback.derivatives(0.3, xr, u, p)
            assert a.tobytes() == b.tobytes() == c.tobytes(), path
            a, b = old_out(0.3, xr, u, p), cm.outputs(0.3, xr, u, p)
            assert a.tobytes() == b.tobytes(), path
        cm.derivatives(0.0, x, u, p)
        old_der(0.0, x, u, p)  # loads the buffers of the bare call
        cases = {
            "old": (old_der, (0.0, x, u, p)),
            "der": (cm.derivatives, (0.0, x, u, p)),
            "ctypes": (fallback.derivatives, (0.0, x, u, p)),
            "bare": (fallback._der_fn, (0.0, fallback._xp, fallback._up, fallback._pp, fallback._dp, fallback._wp)),
            "empty": (empty, (0.0, fallback._xp, fallback._up, fallback._pp, fallback._dp, fallback._wp)),
            "old_out": (old_out, (0.0, x, u, p)),
            "out": (cm.outputs, (0.0, x, u, p)),
        }
        note = aba_case(cases, ROOT / path, rng)
        best = interleaved(cases, repeat=args.repeat)
        us = {k: v * 1e6 for k, v in best.items()}
        print(f"{path:32s} {len(x):3d} " + " ".join(f"{us[k]:7.2f}" for k in cases if k != "aba")
              + f"  {us['old'] / us['der']:.2f}x", flush=True)
        if "aba" in us:
            print(f"    pinocchio ABA {us['aba']:.2f} us ({note}): old / ABA {us['old'] / us['aba']:.2f},"
                  f" der / ABA {us['der'] / us['aba']:.2f}, bare / ABA {us['bare'] / us['aba']:.2f}")
        elif note:
            print(f"    {note}")
    print("load average " + " ".join(f"{v:.2f}" for v in os.getloadavg()))


if __name__ == "__main__":
    main()

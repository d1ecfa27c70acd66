"""A small CPython extension that calls a loaded model's C functions (issue 9).

Stage: a utility of :class:`bondgraph.codegen.c.CModel`.  Through ctypes one
``CModel.derivatives`` call costs about three times the model's C function
on small models: three copies in, one out, and ctypes' conversion of six
arguments.  The extension ``_bg_pycall`` does the same work in one
``METH_FASTCALL`` call: when ``t`` is a number and ``x``, ``u``, ``p`` are
aligned native float64 vectors of the right lengths, it copies them into the
model's own buffers (``memcpy``), calls the very C function that ctypes calls,
on the very same buffers (and work array: warm starts and error codes are
shared), and returns a fresh copy of the result buffer.  Any other argument
(a list, another dtype, a strided view, a wrong length, ...) returns None and
the caller takes its ctypes path, so results, errors and their messages are
those of that path, bit for bit.

The module does not depend on the model: the function addresses and the
buffers are passed to :class:`Caller` when a model is loaded.  It is built
once per Python, NumPy and compiler, as ``pycall-<key>.ext`` in the folder of
the compiled models (:func:`bondgraph.codegen.c._cache_dir`), where the key
is a SHA-256 of its C text, the compiler command, the compiler binary, the
Python and NumPy versions and headers, and the platform; it is signed and
verified like the model libraries (:func:`bondgraph.cache.sign_file`,
:func:`bondgraph.cache.verify_file`) before it is imported.  Building it
costs about a second of gcc, so a process builds it only after
:data:`BUILD_AFTER` calls of its models through ctypes (a verified copy in
the cache is used at once).  Without a compiler, ``Python.h`` or NumPy's
headers, or with ``BONDGRAPH_PYCALL=0``, everything stays on ctypes, silently.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["BUILD_AFTER", "enabled", "module", "caller_for", "count_call", "addr_function"]

#: ctypes calls (all models of the process together) after which the
#: extension is built when no verified copy is in the cache.
BUILD_AFTER = 20000

_SOURCE = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

typedef int (*bg_fn)(double, const double *, const double *, const double *, double *, double *);

typedef struct {
    PyObject_HEAD
    bg_fn der, out;
    Py_ssize_t nx, nu, np, ny;
    double *x, *u, *p, *dx, *y, *w;
    PyObject *keep;
} Caller;

static int plain(PyObject *o, Py_ssize_t n)
{
    PyArrayObject *a;
    if (!PyArray_CheckExact(o))
        return 0;
    a = (PyArrayObject *)o;
    return PyArray_NDIM(a) == 1 && PyArray_DIM(a, 0) == n && PyArray_TYPE(a) == NPY_DOUBLE
        && PyArray_ISCARRAY_RO(a);
}

static PyObject *call(Caller *self, PyObject *const *args, Py_ssize_t nargs, bg_fn fn, double *res,
                      Py_ssize_t nres)
{
    double t;
    int rc;
    npy_intp dim = nres;
    PyObject *r;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "expected 4 arguments (t, x, u, p)");
        return NULL;
    }
    if (PyFloat_Check(args[0]))
        t = PyFloat_AS_DOUBLE(args[0]);
    else if (PyLong_CheckExact(args[0])) {
        t = PyLong_AsDouble(args[0]);
        if (t == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            Py_RETURN_NONE;
        }
    } else
        Py_RETURN_NONE;
    if (!plain(args[1], self->nx) || !plain(args[2], self->nu) || !plain(args[3], self->np))
        Py_RETURN_NONE;
    if (self->nx)
        memmove(self->x, PyArray_DATA((PyArrayObject *)args[1]), (size_t)self->nx * sizeof(double));
    if (self->nu)
        memmove(self->u, PyArray_DATA((PyArrayObject *)args[2]), (size_t)self->nu * sizeof(double));
    if (self->np)
        memmove(self->p, PyArray_DATA((PyArrayObject *)args[3]), (size_t)self->np * sizeof(double));
    rc = fn(t, self->x, self->u, self->p, res, self->w);
    if (rc)
        return PyLong_FromLong(rc);
    r = PyArray_SimpleNew(1, &dim, NPY_DOUBLE);
    if (r != NULL && nres)
        memcpy(PyArray_DATA((PyArrayObject *)r), res, (size_t)nres * sizeof(double));
    return r;
}

static PyObject *derivatives(Caller *self, PyObject *const *args, Py_ssize_t nargs)
{
    return call(self, args, nargs, self->der, self->dx, self->nx);
}

static PyObject *outputs(Caller *self, PyObject *const *args, Py_ssize_t nargs)
{
    return call(self, args, nargs, self->out, self->y, self->ny);
}

static int init(Caller *self, PyObject *args, PyObject *kw)
{
    unsigned long long der, out, x, u, p, dx, y, w;
    PyObject *keep;
    (void)kw;
    if (!PyArg_ParseTuple(args, "KK(nnnn)(KKKKKK)O", &der, &out, &self->nx, &self->nu, &self->np, &self->ny,
                          &x, &u, &p, &dx, &y, &w, &keep))
        return -1;
    self->der = (bg_fn)(uintptr_t)der;
    self->out = (bg_fn)(uintptr_t)out;
    self->x = (double *)(uintptr_t)x;
    self->u = (double *)(uintptr_t)u;
    self->p = (double *)(uintptr_t)p;
    self->dx = (double *)(uintptr_t)dx;
    self->y = (double *)(uintptr_t)y;
    self->w = (double *)(uintptr_t)w;
    Py_INCREF(keep);
    Py_XSETREF(self->keep, keep);
    return 0;
}

static void dealloc(Caller *self)
{
    Py_XDECREF(self->keep);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef methods[] = {
    {"derivatives", (PyCFunction)(void (*)(void))derivatives, METH_FASTCALL,
     "derivatives(t, x, u, p): dx (a new array), the failure code (int), or None (not plain vectors)"},
    {"outputs", (PyCFunction)(void (*)(void))outputs, METH_FASTCALL, "outputs(t, x, u, p): like derivatives"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject CallerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "_bg_pycall.Caller",
    .tp_basicsize = sizeof(Caller),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Caller(der, out, (nx, nu, np, ny), (x, u, p, dx, y, work), keep)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)init,
    .tp_dealloc = (destructor)dealloc,
    .tp_methods = methods,
};

static PyObject *addr(PyObject *mod, PyObject *a)
{
    (void)mod;
    if (!PyArray_Check(a)) {
        PyErr_SetString(PyExc_TypeError, "addr() takes a NumPy array");
        return NULL;
    }
    return PyLong_FromVoidPtr(PyArray_DATA((PyArrayObject *)a));
}

static PyMethodDef functions[] = {
    {"addr", addr, METH_O, "addr(a): the address of a NumPy array's data (a.ctypes.data, faster)"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "_bg_pycall", NULL, -1, functions};

PyMODINIT_FUNC PyInit__bg_pycall(void)
{
    PyObject *m;
    import_array();
    if (PyType_Ready(&CallerType) < 0)
        return NULL;
    m = PyModule_Create(&moduledef);
    if (m == NULL)
        return NULL;
    Py_INCREF(&CallerType);
    if (PyModule_AddObject(m, "Caller", (PyObject *)&CallerType) < 0) {
        Py_DECREF(&CallerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
"""

_NAME = "_bg_pycall"
#: the loaded module, why it could not be had (per compiler command), the ctypes calls counted
_state: dict = {"module": None, "failed": {}, "calls": 0}
_PATHS: dict = {}


def enabled() -> bool:
    """False when ``BONDGRAPH_PYCALL`` is ``0`` (or ``off``, ``no``, ``false``)."""
    return os.environ.get("BONDGRAPH_PYCALL", "1").strip().lower() not in ("0", "off", "no", "false")


def _command() -> list[str] | None:
    cc = os.environ.get("BONDGRAPH_CC") or "gcc"
    include = sysconfig.get_paths().get("include")
    if not include or not os.path.isfile(os.path.join(include, "Python.h")):
        return None
    np_include = np.get_include()
    if not os.path.isfile(os.path.join(np_include, "numpy", "arrayobject.h")):
        return None
    return [cc, "-shared", "-fPIC", "-O2", f"-I{include}", f"-I{np_include}"]


def _path(cmd: list[str], folder: Path) -> Path:
    key = (tuple(cmd), folder)
    if key not in _PATHS:
        _PATHS[key] = _key_path(cmd, folder)
    return _PATHS[key]


def _key_path(cmd: list[str], folder: Path) -> Path:
    exe = shutil.which(cmd[0]) or cmd[0]
    try:
        st = os.stat(exe)
        ident = f"{os.path.realpath(exe)}:{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        ident = exe
    headers = b"".join(f.read_bytes() for f in (Path(cmd[-2][2:], "Python.h"), Path(cmd[-2][2:], "pyconfig.h"),
                                                Path(cmd[-1][2:], "numpy", "_numpyconfig.h")) if f.is_file())
    h = hashlib.sha256()
    for part in (_SOURCE.encode(), " ".join(cmd).encode(), ident.encode(), sys.version.encode(),
                 str(sysconfig.get_config_var("EXT_SUFFIX")).encode(), np.__version__.encode(),
                 sys.platform.encode(), headers):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return folder / f"pycall-{h.hexdigest()[:20]}.ext"


def _import(path: Path):
    import importlib.machinery
    import importlib.util

    loader = importlib.machinery.ExtensionFileLoader(_NAME, str(path))
    spec = importlib.util.spec_from_file_location(_NAME, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _build(cmd: list[str], so: Path) -> None:
    from .. import cache

    build = Path(tempfile.mkdtemp(prefix=".build-", dir=so.parent))
    try:
        src, out = build / "pycall.c", build / so.name
        src.write_text(_SOURCE, encoding="utf-8")
        proc = subprocess.run(cmd + ["-o", out.name, src.name], cwd=build, capture_output=True, text=True,
                              timeout=300)
        if proc.returncode != 0 or not out.is_file():
            raise OSError(f"the extension does not compile: {proc.stderr[-500:]}")
        cache.sign_file(out, so)
    finally:
        shutil.rmtree(build, ignore_errors=True)


def module(build: bool = False):
    """The loaded extension module, or None.

    ``build``: compile it now if no verified copy is in the cache (otherwise
    only a cached copy is imported).  A failure is remembered for the process
    and compiler command (no second attempt).
    """
    if _state["module"] is not None or not enabled():
        return _state["module"]
    from .. import cache
    from .c import _cache_dir

    cmd = _command()
    if cmd is None:
        _state["failed"][None] = "no Python.h or NumPy headers"
        return None
    if tuple(cmd) in _state["failed"]:
        return None
    try:
        so = _path(cmd, _cache_dir())
        if not cache.verify_file(so):
            if not build:
                return None
            if shutil.which(cmd[0]) is None:
                _state["failed"][tuple(cmd)] = f"no compiler {cmd[0]}"
                return None
            _build(cmd, so)
            if not cache.verify_file(so):
                _state["failed"][tuple(cmd)] = "the built extension does not verify"
                return None
        _state["module"] = _import(so)
    except Exception as e:  # noqa: BLE001 (whatever goes wrong, the ctypes path stays: silently)
        _state["failed"][tuple(cmd)] = f"{type(e).__name__}: {e}"
    return _state["module"]


def _ctypes_addr(a: np.ndarray) -> int:
    return a.ctypes.data


def addr_function():
    """``addr(a) -> a.ctypes.data`` for NumPy arrays: the extension's (about 20x faster) when loaded."""
    mod = _state["module"]
    return _ctypes_addr if mod is None else mod.addr


def caller_for(model, build: bool = False):
    """A :class:`Caller` on ``model``'s functions and buffers (a CModel), or None."""
    mod = module(build)
    if mod is None:
        return None
    addr = [ctypes.cast(f, ctypes.c_void_p).value for f in (model._der_fn, model._out_fn)]
    sizes = (model.nx, model.nu, model.np, model.ny)
    bufs = (model._xp, model._up, model._pp, model._dp, model._yp, model._wp)
    keep = (model._lib, model._xb, model._ub, model._pb, model._db, model._yb, model._wb)
    return mod.Caller(addr[0], addr[1], sizes, bufs, keep)


def count_call() -> bool:
    """Count a ctypes call; True from the :data:`BUILD_AFTER`-th on (time to build the extension)."""
    _state["calls"] += 1
    return _state["calls"] >= BUILD_AFTER

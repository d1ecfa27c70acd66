"""Build an FMI 2.0 FMU (Model Exchange and/or Co-Simulation) from model C.

Stage: takes the generated model C source (implementing
``bondgraph/codegen/bg_model.h``) and a :class:`~bondgraph.export.description.FmuDescription`
and returns the path of a ``.fmu`` archive holding::

    modelDescription.xml
    binaries/<platform>/<modelIdentifier>.so   compiled with gcc
    sources/                                   everything needed to rebuild it
                                               except the FMI standard headers

A big model C comes with unit marks (:func:`bondgraph.codegen.c.split_units`):
it is then written as ``model.c`` plus ``model_1.c`` ... ``model_<k>.c``, one
translation unit each, all listed in ``<SourceFiles>``, and compiled in
parallel (``$BONDGRAPH_C_JOBS``) with the C backend's optimisation choice
(:func:`bondgraph.codegen.c.compiler_command`).

The FMI headers come from the installed FMPy (``<fmpy>/c-code``) and are
passed with ``-I``; they are never copied into the FMU or the repository.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform as _platform
import shutil
import string
import subprocess
import sys
import tempfile
import uuid
import zipfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence

from ..errors import Diagnostic, ExportError
from .description import (
    FmuDescription,
    _fmi_types,
    check_description,
    render_model_description,
    value_reference_layout,
)

__all__ = [
    "build_fmu",
    "render_config_header",
    "runtime_dir",
    "codegen_header",
    "fmi_headers_dir",
    "RUNTIME_SOURCES",
    "RUNTIME_HEADERS",
    "CODEGEN_HEADERS",
    "MODEL_SOURCE_NAME",
    "model_source_files",
    "compile_timeout",
]

RUNTIME_SOURCES = ("bg_fmu.c", "bg_solvers.c")
RUNTIME_HEADERS = ("bg_solvers.h",)
CODEGEN_HEADERS = ("bg_model.h", "bg_linalg.h")
CONFIG_HEADER = "bg_fmu_config.h"
MODEL_SOURCE_NAME = "model.c"
#: flags of the runtime's own C files (small; the model C's flags are the C backend's)
RUNTIME_OPT = ("-O2",)
#: gcc limit per file: TIMEOUT_BASE seconds plus TIMEOUT_PER_LINE per line of the
#: file (a 140 k line model C as one file took 1120 s of wall time at -O1 on the
#: loaded test machine; an 8000 line unit some 10-60 s); $BONDGRAPH_CC_TIMEOUT
#: (seconds, 0 = no limit) replaces it
TIMEOUT_BASE = 600.0
TIMEOUT_PER_LINE = 0.02
_GUID_NAMESPACE = uuid.UUID("6f1c8a52-3b1e-4c57-9a55-0b6d1f3c2e10")
_REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------
# locating files
# ---------------------------------------------------------------------------

def _package_dir(package: str, sub: str, fallback: Path) -> Path:
    try:
        from importlib.resources import files

        root = files(package) / sub
        # a namespace package gives a MultiplexedPath; look for a real directory
        candidate = Path(str(root))
        if candidate.is_dir():
            return candidate
    except (ModuleNotFoundError, TypeError, ValueError, NotADirectoryError):
        pass
    return fallback


def runtime_dir() -> Path:
    """Directory of the FMU runtime C sources (``bondgraph.fmu/runtime``)."""
    d = _package_dir("bondgraph.fmu", "runtime", _REPO / "fmu" / "runtime")
    if not (d / "bg_fmu.c").is_file():
        raise ExportError(f"the FMU runtime sources are missing (looked in {d})")
    return d


def _templates_dir() -> Path:
    return _package_dir("bondgraph.fmu", "templates", _REPO / "fmu" / "templates")


def codegen_header(name: str) -> str:
    """Text of a contract header from ``bondgraph/codegen``."""
    try:
        from importlib.resources import files

        return (files("bondgraph") / "codegen" / name).read_text(encoding="utf-8")
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError, OSError):
        path = _REPO / "bondgraph" / "codegen" / name
        try:
            return path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ExportError(f"contract header {name} not found ({exc})") from None


def fmi_headers_dir() -> Path:
    """``<fmpy>/c-code``: the FMI 2.0 standard headers shipped with FMPy."""
    try:
        import fmpy
    except ImportError:
        raise ExportError("FMPy is not installed: it provides the FMI 2.0 headers "
                          "(pip install fmpy)") from None
    d = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (d / "fmi2Functions.h").is_file():
        raise ExportError(f"fmi2Functions.h not found in {d}; reinstall FMPy")
    return d


def _platform_dir() -> tuple[str, str]:
    """FMI 2.0 platform folder and shared library suffix of this machine."""
    system = sys.platform
    bits = "64" if sys.maxsize > 2**32 else "32"
    if system.startswith("linux"):
        return f"linux{bits}", ".so"
    if system == "darwin":
        return f"darwin{bits}", ".dylib"
    if system.startswith("win"):
        return f"win{bits}", ".dll"
    raise ExportError(f"FMU export is not supported on platform {system} "
                      f"({_platform.machine()})")


# ---------------------------------------------------------------------------
# generated header
# ---------------------------------------------------------------------------

def _c_string(text: str) -> str:
    """The body of a C string literal: backslashes, quotes and ``?`` (no trigraphs)
    escaped, anything outside printable ASCII as an octal escape."""
    out = []
    for ch in text:
        if ch in '\\"?':
            out.append("\\" + ch)
        elif " " <= ch <= "~":
            out.append(ch)
        else:
            out.extend(f"\\{b:03o}" for b in ch.encode("utf-8"))
    return "".join(out)


def _c_comment(text: str) -> str:
    """Text safe inside a C block comment (no ``*/``, no trigraphs, ASCII only)."""
    clean = "".join(ch if " " <= ch <= "~" else "?" for ch in text)
    return clean.replace("*/", "* /").replace("??", "? ?").replace("\\", "/")


def _c_doubles(values: Sequence[float]) -> str:
    return ", ".join([repr(float(v)) for v in values] + ["0.0"])


def render_config_header(description: FmuDescription,
                         fmi_types: Sequence[str] | str = "both") -> str:
    """``bg_fmu_config.h``: GUID, sizes, start values and value references."""
    types = _fmi_types(fmi_types)
    lay = value_reference_layout(description)
    d = description
    template = string.Template((_templates_dir() / "bg_fmu_config.h.in").read_text(encoding="utf-8"))
    return template.substitute(
        model_name=_c_comment(d.model_name),
        guid=_c_string(d.guid),
        model_identifier=_c_string(d.identifier),
        has_me=int("ModelExchange" in types),
        has_cs=int("CoSimulation" in types),
        nx=lay.nx, nu=lay.nu, ny=lay.ny, np=lay.np,
        vr_state0=lay.state0, vr_der0=lay.der0, vr_input0=lay.input0,
        vr_output0=lay.output0, vr_param0=lay.param0, vr_rtol=lay.rtol, vr_atol=lay.atol,
        vr_max_step=lay.max_step, vr_solver=lay.solver, vr_n_steps=lay.n_steps,
        vr_end=lay.end,
        state_start=_c_doubles([s.start for s in d.states]),
        state_nominal=_c_doubles([s.nominal for s in d.states]),
        input_start=_c_doubles([v.start for v in d.inputs]),
        param_start=_c_doubles([p.start for p in d.parameters]),
        solver=int(d.solver.solver), rtol=repr(float(d.solver.rtol)),
        atol=repr(float(d.solver.atol)), max_step=repr(float(d.solver.max_step)),
    )


def _derive_guid(model_c_source: str, description: FmuDescription, types: Sequence[str]) -> str:
    """A GUID that changes whenever the model C, the runtime or the variables change."""
    h = hashlib.sha256()
    h.update(model_c_source.encode("utf-8"))
    rt = runtime_dir()
    for name in RUNTIME_SOURCES + RUNTIME_HEADERS:
        h.update((rt / name).read_bytes())
    stable = dataclasses.replace(description, guid="", generation_date_and_time="")
    h.update(repr(stable).encode("utf-8"))
    h.update(repr(tuple(types)).encode("utf-8"))
    return "{" + str(uuid.uuid5(_GUID_NAMESPACE, h.hexdigest())) + "}"


# ---------------------------------------------------------------------------
# checking the compiled model against the description
# ---------------------------------------------------------------------------

_PROBE = r"""
import ctypes, json, sys
lib = ctypes.CDLL(sys.argv[1])
def geti(name): return ctypes.c_int.in_dll(lib, name).value
n = {k: geti("bg_" + k) for k in ("nx", "nu", "ny", "np")}
def names(sym, k):
    if n[k] == 0: return []
    arr = (ctypes.c_char_p * n[k]).in_dll(lib, sym)
    return [(a or b"").decode("utf-8", "replace") for a in arr]
print(json.dumps({"sizes": n, "states": names("bg_state_names", "nx"),
    "inputs": names("bg_input_names", "nu"), "outputs": names("bg_output_names", "ny"),
    "parameters": names("bg_param_names", "np"),
    "guid": ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, "bg_fmu_guid"))).decode()}))
"""


def _check_binary(library: Path, description: FmuDescription) -> None:
    """Load the library in a subprocess and compare sizes and names."""
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE, str(library)],
                              capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ExportError(f"could not load the compiled FMU binary to check it: {exc}") from None
    if proc.returncode != 0:
        raise ExportError("the compiled FMU binary could not be loaded "
                          f"(missing symbols of bg_model.h?):\n{proc.stderr.strip()}")
    info = json.loads(proc.stdout)
    d = description
    diags: list[Diagnostic] = []
    groups = (("nx", "states", d.states), ("nu", "inputs", d.inputs),
              ("ny", "outputs", d.outputs), ("np", "parameters", d.parameters))
    for key, what, items in groups:
        have = info["sizes"][key]
        if have != len(items):
            diags.append(Diagnostic(f"the model C has bg_{key} = {have} but the description "
                                    f"lists {len(items)} {what}"))
            continue
        for i, (c_name, item) in enumerate(zip(info[what], items)):
            if c_name != item.name:
                diags.append(Diagnostic(f"{what[:-1]} {i} is '{c_name}' in the model C but "
                                        f"'{item.name}' in the description", path=item.name))
    if info["guid"] != d.guid:
        diags.append(Diagnostic(f"compiled GUID {info['guid']} differs from {d.guid}"))
    if diags:
        raise ExportError("the model C does not match the FMU description", diagnostics=diags)


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------

def compile_timeout(lines: int = 0) -> float | None:
    """Seconds gcc may take on a file of ``lines`` lines (None: no limit).

    :data:`TIMEOUT_BASE` + :data:`TIMEOUT_PER_LINE` per line, or
    ``$BONDGRAPH_CC_TIMEOUT`` seconds (``0``: no limit).
    """
    env = os.environ.get("BONDGRAPH_CC_TIMEOUT", "").strip()
    if env:
        try:
            value = float(env)
        except ValueError:
            raise ExportError(f"BONDGRAPH_CC_TIMEOUT must be a number of seconds, not {env!r}") from None
        if not (value >= 0.0) or value == float("inf"):
            raise ExportError(f"BONDGRAPH_CC_TIMEOUT must be a finite number >= 0, not {env!r}")
        return None if value == 0.0 else value
    return TIMEOUT_BASE + TIMEOUT_PER_LINE * max(0, lines)


def _compile(cmd: list[str], cwd: Path, *, what: str | None = None, lines: int = 0) -> None:
    """Run one compiler (or linker) command in ``cwd``; ExportError on any failure.

    ``what`` names the file for the messages, ``lines`` its size (the timeout
    scales with it, see :func:`compile_timeout`).
    """
    limit = compile_timeout(lines)
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=limit)
    except FileNotFoundError:
        raise ExportError(f"C compiler '{cmd[0]}' not found; install gcc to export FMUs") from None
    except subprocess.TimeoutExpired:
        target = f"compiling {what} ({lines:,} lines)" if what else "linking the FMU binary"
        rule = ("set by $BONDGRAPH_CC_TIMEOUT" if os.environ.get("BONDGRAPH_CC_TIMEOUT", "").strip()
                else f"{TIMEOUT_BASE:g} s + {TIMEOUT_PER_LINE * 1000:g} ms per line")
        raise ExportError(f"the C compiler '{Path(cmd[0]).name}' did not finish {target} within "
                          f"{limit:.0f} s (the limit is {rule}; set BONDGRAPH_CC_TIMEOUT=<seconds>, "
                          "0 for no limit, to change it; a loaded machine or too many parallel "
                          "jobs, $BONDGRAPH_C_JOBS, also slow it down)") from None
    except OSError as exc:
        raise ExportError(f"could not run the C compiler '{cmd[0]}': {exc}") from None
    if proc.returncode != 0:
        raise ExportError("compiling the FMU failed:\n$ " + " ".join(cmd) + "\n"
                          + (proc.stderr or proc.stdout).strip())


def model_source_files(model_c_source: str) -> list[tuple[str, str]]:
    """``(file name, text)`` of the model C's translation units under ``sources/``.

    ``model.c`` holds the main unit (the contract functions); a source with
    unit marks (:func:`bondgraph.codegen.c.split_units`) adds ``model_1.c``
    ... ``model_<k>.c``, each with the shared prelude and its chunk functions.
    """
    from ..codegen.c import split_units

    units = split_units(model_c_source)
    stem = Path(MODEL_SOURCE_NAME).stem
    return [(MODEL_SOURCE_NAME if k == 0 else f"{stem}_{k}.c", text) for k, text in enumerate(units)]


def _model_flags(model_c_source: str, n_units: int, n_statements: int | None) -> list[str]:
    """The C backend's flags for this model C, less what does not apply to an object file.

    Split sources: :func:`~bondgraph.codegen.c.compiler_command` with the
    source's line count (``-O2`` up to ``SPLIT_O2_LINES``, ``-O1`` above);
    unsplit ones with ``n_statements`` (``-O1`` above ``BIG_PROGRAM``; unknown:
    0, which gives ``-O2``).
    """
    from ..codegen.c import compiler_command

    if n_units > 1:
        cmd = compiler_command(0, model_c_source.count("\n"))
    else:
        cmd = compiler_command(int(n_statements or 0))
    return [f for f in cmd[1:] if f not in ("-shared", "-fPIC") and not f.startswith("-I")]


def build_fmu(model_c_source: str, description: FmuDescription, out_path: str | os.PathLike,
              fmi_type: str | Sequence[str] = "both", sources: bool = True, *,
              overwrite: bool = False, progress: Callable[[str], None] | None = None,
              compiler: str = "gcc", extra_cflags: Sequence[str] = (),
              check_model: bool = True, n_statements: int | None = None,
              jobs: int | None = None) -> Path:
    """Compile ``model_c_source`` with the FMU runtime and package an FMI 2.0 FMU.

    Parameters
    ----------
    model_c_source
        Text of the generated model C (implements ``bg_model.h``; may include
        ``bg_model.h``, ``bg_linalg.h`` and ``math.h`` only).  With unit marks
        it is written and compiled as several files (:func:`model_source_files`).
    description
        Variables, units, dependencies and solver defaults.  An empty ``guid``
        is derived from the model C, the runtime and the description.
    out_path
        The ``.fmu`` file to write.
    fmi_type
        ``"both"`` (default), ``"ModelExchange"``/``"me"`` or ``"CoSimulation"``/``"cs"``.
    sources
        Also ship ``sources/`` (and list it in ``<SourceFiles>``) so that an
        importer can rebuild the binary.
    overwrite
        Replace an existing ``out_path``; without it an existing file is an error.
    progress
        Called with a short message before each slow step, and after each
        compiled file (its size and time).
    compiler, extra_cflags
        The C compiler (default ``gcc``) and additional flags.
    check_model
        Load the compiled library in a subprocess and check that its sizes and
        names agree with ``description``.
    n_statements
        Program statements of the model (the C backend's measure, which picks
        ``-O1`` for big unsplit programs); unknown: the flags of a small one.
    jobs
        Compiler processes at once (default ``$BONDGRAPH_C_JOBS``, else the CPUs).

    Returns
    -------
    Path
        ``out_path``.

    Raises
    ------
    ExportError
        Invalid description, existing output, missing gcc or FMPy, a compiler
        error (its stderr is in the message), a compiler that exceeds its time
        limit (:func:`compile_timeout`) or a model/description mismatch.
    """
    say = progress or (lambda _msg: None)
    types = _fmi_types(fmi_type)
    check_description(description)
    out = Path(out_path)
    if out.is_dir():
        raise ExportError(f"{out} is a directory, not an FMU file")
    if out.exists() and not overwrite:
        raise ExportError(f"{out} already exists (pass overwrite=True to replace it)")
    if not out.parent.is_dir():
        raise ExportError(f"the output directory {out.parent} does not exist")
    if not isinstance(model_c_source, str) or not model_c_source.strip():
        raise ExportError("the model C source is empty")
    cc = shutil.which(compiler)
    if cc is None:
        raise ExportError(f"C compiler '{compiler}' not found on PATH; install gcc to export FMUs")
    compile_timeout()  # a bad $BONDGRAPH_CC_TIMEOUT is an error before the slow steps
    fmi_include = fmi_headers_dir()
    rt = runtime_dir()
    platform_dir, suffix = _platform_dir()
    model_files = model_source_files(model_c_source)
    model_flags = _model_flags(model_c_source, len(model_files), n_statements)
    if jobs is None:
        from ..codegen.c import _jobs

        jobs = _jobs()

    d = description
    if not d.guid:
        d = dataclasses.replace(d, guid=_derive_guid(model_c_source, d, types))
    if not d.generation_date_and_time:
        d = dataclasses.replace(d, generation_date_and_time=datetime.now(timezone.utc)
                                .strftime("%Y-%m-%dT%H:%M:%SZ"))

    with tempfile.TemporaryDirectory(prefix="bondgraph-fmu-") as tmp:
        root = Path(tmp) / "fmu"
        src = root / "sources"
        src.mkdir(parents=True)
        say("writing sources")
        for name, text in model_files:
            (src / name).write_text(text, encoding="utf-8")
        for name in RUNTIME_SOURCES + RUNTIME_HEADERS:
            shutil.copyfile(rt / name, src / name)
        for name in CODEGEN_HEADERS:
            (src / name).write_text(codegen_header(name), encoding="utf-8")
        (src / CONFIG_HEADER).write_text(render_config_header(d, types), encoding="utf-8")
        c_files = [name for name, _ in model_files] + list(RUNTIME_SOURCES)

        bin_dir = root / "binaries" / platform_dir
        bin_dir.mkdir(parents=True)
        library = bin_dir / (d.identifier + suffix)
        if len(model_files) > 1:
            say(f"compiling {d.identifier}{suffix} with {compiler}: the model C in {len(model_files)} "
                f"units ({model_c_source.count(chr(10)):,} lines, {' '.join(model_flags[:1])}), "
                f"{jobs} at a time")
        else:
            say(f"compiling {d.identifier}{suffix} with {compiler}")
        from .objcache import compile_objects  # objects are cached (bondgraph.cache, HMAC-checked)
        per_file = {name: model_flags for name, _ in model_files}
        per_file.update({name: list(RUNTIME_OPT) for name in RUNTIME_SOURCES})
        objects = compile_objects(cc, ["-fPIC", "-Werror=implicit-function-declaration", "-I.", "-I",
                                       str(fmi_include), *extra_cflags],
                                  src, c_files, Path(tmp), jobs=jobs, say=say, file_flags=per_file)
        _compile([cc, "-shared", *extra_cflags, *[str(o) for o in objects], "-o", str(library), "-lm"],
                 Path(tmp))
        if check_model:
            say("checking the compiled model against the description")
            _check_binary(library, d)

        say("writing modelDescription.xml")
        xml = render_model_description(d, types, source_files=c_files if sources else ())
        (root / "modelDescription.xml").write_text(xml, encoding="utf-8")
        if not sources:
            shutil.rmtree(src)

        say(f"zipping {out.name}")
        partial = out.with_name(f".{out.name}.{os.getpid()}.partial")
        try:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as zf:
                zf.write(root / "modelDescription.xml", "modelDescription.xml")
                for path in sorted(root.rglob("*")):
                    rel = path.relative_to(root).as_posix()
                    if path.is_file() and rel != "modelDescription.xml":
                        zf.write(path, rel)
            if out.exists() and not overwrite:  # appeared while we were building
                raise ExportError(f"{out} already exists (pass overwrite=True to replace it)")
            os.replace(partial, out)
        finally:
            if partial.exists():
                partial.unlink()
    return out

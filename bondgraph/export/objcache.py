"""Compiled object files of FMU builds, kept in the private cache folder.

Stage: a utility of :func:`bondgraph.export.fmu.build_fmu`.  Every C file of
an FMU is compiled to an object file on its own (``gcc -c``) and the objects
are linked into the shared library.  An object is reused when the same
compiler command, the same compiler binary, the same C text and the same
headers produced it before:

* ``bg_solvers.c`` does not depend on the model, so it is compiled once for
  every model;
* ``bg_fmu.c`` includes the generated ``bg_fmu_config.h`` (GUID, sizes,
  start values), so it is reused only for the same description;
* the model C is reused when the model, the code generator and the flags
  are unchanged (exporting the same model again, with other solver defaults
  or another output file, only links); a split model C (``model.c``,
  ``model_1.c``, ...) is cached unit by unit.

The key is a SHA-256 of the compiler command, the resolved compiler path with
its size and modification time, the platform, the C text and the names and
texts of the headers of the source folder that the file includes, directly
or through another header (so a change in any of them, generated or not, is
a new key; a computed ``#include`` brings in every header of the folder).
The FMI headers are found, and keyed, the same way in FMPy's folder.  Entries are signed and checked with
:func:`bondgraph.cache.sign_file` / :func:`bondgraph.cache.verify_file`
(HMAC-SHA256 with the per-user secret): a damaged or planted object is
compiled again, never linked.  With caching off (``BONDGRAPH_CACHE_DIR=``) or
an unusable cache folder, objects are compiled in the build folder and
thrown away.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Mapping, Sequence


__all__ = ["compile_objects", "object_key"]

_PREFIX = "fmu_"


def _compiler_identity(cc: str) -> str:
    try:
        st = os.stat(cc)
        return f"{os.path.realpath(cc)}:{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        return cc


def object_key(c_text: bytes, headers: Sequence[bytes], cmd: Sequence[str]) -> str:
    """The cache key of one object file (hex SHA-256, 32 digits)."""
    h = hashlib.sha256()
    for part in (" ".join(cmd).encode(), _compiler_identity(cmd[0]).encode(),
                 sys.platform.encode(), c_text, *headers):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()[:32]


def _folder() -> Path | None:
    from .. import cache

    try:
        folder, _why = cache.cache_folder()
    except OSError:
        return None
    return folder


_INCLUDE = re.compile(rb'^[ \t]*#[ \t]*include[ \t]*"([^"]+)"', re.M)


def _include_dirs(src: Path, flags: Sequence[str]) -> list[Path]:
    dirs, it = [src], iter(flags)
    for f in it:
        d = next(it, None) if f == "-I" else (f[2:] if f.startswith("-I") else None)
        if d and d != ".":
            dirs.append(Path(d))
    return dirs


def _included(dirs: Sequence[Path], name: str) -> list[bytes]:
    """Names and texts of the headers that ``dirs[0]/name`` includes, directly or not.

    Quoted includes are looked up in ``dirs`` (the source folder first, then the
    ``-I`` folders of the command, as gcc does) and followed; system headers
    (``<...>``) are not part of the key.  A computed include (``#include MACRO``)
    makes every header of the source folder part of the key.
    """
    src = dirs[0]
    text = (src / name).read_bytes()
    if re.search(rb'^[ \t]*#[ \t]*include[ \t]*[^"< \t]', text, re.M):
        return [p.name.encode() + b"\0" + p.read_bytes() for p in sorted(src.glob("*.h"))]
    seen: dict[str, bytes] = {}
    todo = [m.decode("utf-8", "replace") for m in _INCLUDE.findall(text)]
    while todo:
        h = todo.pop()
        if h in seen:
            continue
        path = next((d / h for d in dirs if (d / h).is_file()), None)
        seen[h] = b"" if path is None else path.read_bytes()
        todo.extend(m.decode("utf-8", "replace") for m in _INCLUDE.findall(seen[h]))
    return [k.encode() + b"\0" + seen[k] for k in sorted(seen)]


def compile_objects(cc: str, flags: Sequence[str], src: Path, c_files: Sequence[str],
                    build: Path, *, jobs: int | None = None,
                    say: Callable[[str], None] = lambda _m: None,
                    file_flags: Mapping[str, Sequence[str]] | None = None) -> list[Path]:
    """Object files (in ``build``) of ``src/<c_files>``: from the cache or compiled now.

    ``flags`` are the compile flags without ``-c``/``-o`` and file names (they
    are part of the key, include paths too: ``src`` itself is the working
    folder of the compiler and must be named as ``-I.``, not by its temporary path);
    ``file_flags[name]`` are added for that file (its optimisation level, say).
    Misses are compiled in parallel (``jobs``, default the number of CPUs, at
    most the number of misses), biggest first; each compiled file is reported
    through ``say`` with its size and time.  After the first failure no new
    compiler starts; the error (an ExportError) is raised once the running
    ones have finished.
    """
    from .. import cache
    from .fmu import _compile as _run

    extra = dict(file_flags or {})
    dirs = _include_dirs(src, flags)
    folder = _folder()
    objects: list[Path] = []
    misses: list[tuple[str, list[str], Path, Path | None, int]] = []
    for name in c_files:
        obj = build / (Path(name).stem + ".o")
        objects.append(obj)
        cmd = [cc, "-c", *flags, *extra.get(name, ())]
        text = (src / name).read_bytes()
        key = object_key(text, _included(dirs, name), cmd)
        entry = folder / f"{_PREFIX}{key}.o" if folder is not None else None
        if entry is not None and cache.verify_file(entry):
            shutil.copyfile(entry, obj)
            continue
        misses.append((name, cmd, obj, entry, text.count(b"\n")))
    if not misses:
        say("compiled objects reused from the cache")
        return objects
    say("compiling " + ", ".join(m[0] for m in misses))
    total = len(misses)
    done = [0]
    lock = threading.Lock()
    failed = threading.Event()

    def one(item: tuple[str, list[str], Path, Path | None, int]) -> None:
        name, cmd, obj, entry, lines = item
        if failed.is_set():
            return
        t0 = time.perf_counter()
        try:
            _run(cmd + [name, "-o", str(obj)], src, what=name, lines=lines)
        except BaseException:
            failed.set()
            raise
        with lock:
            done[0] += 1
            say(f"compiled {name} ({lines:,} lines, {' '.join(f for f in cmd if f.startswith('-O'))}) "
                f"in {time.perf_counter() - t0:.1f} s [{done[0]}/{total}]")
        if entry is None:
            return
        try:  # store a signed copy; a full or changed cache folder only costs the reuse
            fd, tmp = tempfile.mkstemp(dir=entry.parent, prefix=f".{entry.name}.", suffix=".tmp")
            os.close(fd)
            tmp_path = Path(tmp)
            try:
                shutil.copyfile(obj, tmp_path)
                cache.sign_file(tmp_path, entry)
            finally:
                if tmp_path.exists():
                    tmp_path.unlink()
        except OSError:
            pass

    order = sorted(misses, key=lambda m: -m[4])  # the longest first: the last to finish is short
    n = max(1, min(len(misses), jobs or os.cpu_count() or 1))
    if n == 1:
        for item in order:
            one(item)
    else:
        with ThreadPoolExecutor(n) as pool:
            futures = [pool.submit(one, item) for item in order]
            errors = [f.exception() for f in futures]
        first = next((e for e in errors if e is not None), None)
        if first is not None:
            raise first
    return objects

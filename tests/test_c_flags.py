"""The optimisation flags of the C backend: gcc's pass flags only for gcc (no compilation here)."""
import shutil
import stat

import pytest

from bondgraph.codegen import c as cmod


def _fake_compiler(tmp_path, name: str, macros: str):
    """A stand-in compiler whose ``-dM -E`` prints ``macros``."""
    path = tmp_path / name
    path.write_text(f"#!/bin/sh\nprintf '{macros}'\n", encoding="utf-8")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return str(path)


def test_clang_gets_plain_levels(tmp_path, monkeypatch):
    # clang defines __GNUC__ too, but rejects or ignores gcc's pass names
    clang = _fake_compiler(tmp_path, "clang", r"#define __GNUC__ 4\n#define __clang__ 1\n")
    monkeypatch.setattr(cmod, "_GNU", {})
    monkeypatch.setenv("BONDGRAPH_CC", clang)
    big = cmod.compiler_command(10 ** 6)
    assert "-O1" in big and not any(f in big for f in cmod.FAST_BUILD_FLAGS)
    assert cmod.optimisation_flags(10, None) == ["-O2"]
    split = cmod.optimisation_flags(0, 50_000)
    assert split == ["-O1"]


def test_gcc_gets_fast_build_flags(tmp_path, monkeypatch):
    gcc = _fake_compiler(tmp_path, "gcc-fake", r"#define __GNUC__ 12\n#define __GNUC_MINOR__ 2\n")
    monkeypatch.setattr(cmod, "_GNU", {})
    assert cmod.optimisation_flags(0, 50_000, gcc) == ["-O1", *cmod.FAST_BUILD_FLAGS]
    assert cmod.optimisation_flags(cmod.BIG_PROGRAM + 1, None, gcc)[0] == "-O1"
    assert cmod.optimisation_flags(cmod.BIG_PROGRAM, None, gcc) == ["-O2"]


def test_missing_compiler_is_not_an_error_here(monkeypatch):
    # the "not found" message comes later, from _compile
    monkeypatch.setattr(cmod, "_GNU", {})
    assert cmod.optimisation_flags(0, 50_000, "/nonexistent/bg-no-cc") == ["-O1"]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")
def test_real_gcc_is_recognised(monkeypatch):
    monkeypatch.setattr(cmod, "_GNU", {})
    assert cmod._is_gcc("gcc") is True

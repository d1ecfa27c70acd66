"""The installed package, as a user gets it from ``python3 -m pip install .``.

* The tests themselves must import the installed bondgraph, never the source
  tree of this clone (``tests/run_installed.py`` makes sure of that; a plain
  ``pytest`` from the clone fails here on purpose).
* A wheel built from the sources ships every file of ``bondgraph/``,
  ``library/``, ``robots/`` and ``fmu/`` (as ``bondgraph.library``,
  ``bondgraph.robots`` and ``bondgraph.fmu``).
* Installed into a fresh virtual environment and run from an empty folder, the
  ``bondgraph`` command simulates a user's model that does ``import dc_motor``
  (checked against the analytic steady state), exports it as an FMU that fmpy
  runs (checked against ``bondgraph simulate``), and runs ``bondgraph
  crosscheck`` on the bundled finger (checked against the thesis tolerances).
* The README's test command is the one ``.ci/run`` runs.
"""
from __future__ import annotations

import csv
import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import bondgraph

CLONE = Path(__file__).resolve().parents[1]
# top-level source folders and where each is installed inside the wheel
SOURCE_FOLDERS = {"bondgraph": "bondgraph", "library": "bondgraph/library", "robots": "bondgraph/robots",
                  "fmu": "bondgraph/fmu"}
_JUNK = ("__pycache__", ".pyc", ".so", ".o", ".egg-info")


def _source_files() -> dict[str, Path]:
    """Every file of the shipped source folders, keyed by its path inside the wheel."""
    out = {}
    for folder, target in SOURCE_FOLDERS.items():
        for p in sorted((CLONE / folder).rglob("*")):
            rel = p.relative_to(CLONE / folder)
            if p.is_file() and not any(j in part for part in rel.parts for j in _JUNK):
                out[f"{target}/{rel.as_posix()}"] = p
    return out


# ------------------------------------------------------- the suite under test
def test_tests_import_the_installed_package():
    """The suite tests site-packages, not the clone (``python3 tests/run_installed.py``)."""
    here = Path(bondgraph.__file__).resolve()
    assert not here.is_relative_to(CLONE / "bondgraph"), (
        f"the tests imported bondgraph from the source tree ({here}); install the clone "
        f"(python3 -m pip install '.[test]') and run python3 tests/run_installed.py")
    dist = importlib.metadata.distribution("bondgraph-toolkit")
    assert Path(dist.locate_file("bondgraph/__init__.py")).resolve() == here, (
        f"bondgraph comes from {here}, not from the installed distribution {dist.locate_file('')}")
    from bondgraph.resources import fmu_dir, library_dir, robots_dir

    for d in (library_dir(), robots_dir(), fmu_dir()):
        assert d.resolve().is_relative_to(here.parent), f"{d} is not inside the installed package"


# ---------------------------------------------------------------- the wheel
@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (so the build leaves nothing in the clone)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(CLONE / name, src / name)
    for folder in SOURCE_FOLDERS:
        shutil.copytree(CLONE / folder, src / folder, ignore=shutil.ignore_patterns(*("*" + j for j in _JUNK)))
    out = tmp_path_factory.mktemp("wheel")
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "deprecated" not in p.stderr.lower(), p.stderr
    (whl,) = out.glob("bondgraph_toolkit-*.whl")
    return whl


def test_wheel_ships_every_source_file(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        missing = sorted(set(_source_files()) - names)
        assert not missing, f"the wheel lacks {missing}"
        for name, path in _source_files().items():
            assert zf.read(name) == path.read_bytes(), name
        entry = zf.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
    assert re.search(r"^bondgraph\s*=\s*bondgraph\.cli:main$", entry, re.M)
    # the run-time data the issue named, explicitly
    for needed in ("bondgraph/grammar/bg.lark", "bondgraph/codegen/bg_model.h", "bondgraph/codegen/bg_linalg.h",
                   "bondgraph/library/dc_motor.bg", "bondgraph/library/data/finger.json",
                   "bondgraph/robots/finger.bg", "bondgraph/fmu/runtime/bg_fmu.c",
                   "bondgraph/fmu/templates/bg_fmu_config.h.in"):
        assert needed in names


# ------------------------------------------------------ a fresh environment
@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory):
    """A fresh venv holding the wheel; its dependencies are those of the running environment.

    Returns ``(python, bondgraph_script, env, empty_folder)``.  The venv reaches
    the running environment's site-packages through a ``.pth`` file, which
    ``site`` appends *after* the venv's own site-packages, so bondgraph itself
    can only come from the wheel (checked below).
    """
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=300)
    python = root / "bin" / "python"
    p = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
                        "--no-index", "-q", str(wheel)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    # the site folders this test process imports from (its venv's, and any those chain to)
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    deps |= {p for p in sys.path if p.rstrip(os.sep).endswith(("site-packages", "dist-packages"))}
    Path(site, "_test_dependencies.pth").write_text("\n".join(sorted(d for d in deps if Path(d).is_dir())) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "BONDGRAPH_PATH", "BONDGRAPH_DEBUG")}
    env["BONDGRAPH_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    env["MPLBACKEND"] = "Agg"
    empty = tmp_path_factory.mktemp("user")
    return python, root / "bin" / "bondgraph", env, empty


def run(venv, *args, timeout=600):
    python, script, env, cwd = venv
    return subprocess.run([str(script), *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=timeout)


def test_fresh_venv_imports_bondgraph_from_the_wheel(venv):
    python, _, env, cwd = venv
    p = subprocess.run([str(python), "-c", "import bondgraph, sys; print(bondgraph.__file__); print(sys.prefix)"],
                       capture_output=True, text=True, cwd=cwd, env=env, check=True)
    file, prefix = p.stdout.split()
    assert Path(file).resolve().is_relative_to(Path(prefix).resolve()), p.stdout
    assert not Path(file).resolve().is_relative_to(CLONE)


# the user's model: the bundled DCMotor (parameters given explicitly, so the
# analytic check below does not depend on the library's defaults) driving an
# inertia with viscous friction.  B is large enough that every mode has decayed
# by t = 0.5 s (slowest eigenvalue of the linear model about -47.6 1/s).
PARAMS = dict(U=12.0, Ra=1.2, La=0.3e-3, Km=0.05, Ia=1.2e-5, Bm=1e-6, K=50.0, kr=100.0, J=0.01, B=1.0)
USER_MODEL = """\
import dc_motor

model Drive {{
    input U [V] = {U} V "armature voltage"
    param J = {J} kg*m^2 "load inertia"
    param B = {B} N*m*s "load viscous friction"
    DCMotor motor(U = U, Ra = {Ra} Ohm, La = {La} H, Km = {Km} N*m/A, Ia = {Ia} kg*m^2, Bm = {Bm} N*m*s, K = {K} N*m, kr = {kr})
    I Jl = J
    R Bl = B
    motor.load -> Jl
    motor.load -> Bl
    output omega_load [rad/s] = motor.omega_load
    output i [A] = motor.i
}}
"""


def steady_state(U, Ra, Km, Bm, kr, B, **_):
    """Analytic steady state: Km i = (Bm + B/kr^2) w_m and U = Ra i + Km w_m."""
    w_m = Km * U / (Ra * (Bm + B / kr**2) + Km**2)
    return w_m / kr, (U - Km * w_m) / Ra


def read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k.split(" [")[0]: [float(r[k]) for r in rows] for k in rows[0]}  # "i [A]" -> i


@pytest.fixture(scope="module")
def user_model(venv):
    path = venv[3] / "drive.bg"
    path.write_text(USER_MODEL.format(**PARAMS))
    return path


@pytest.fixture(scope="module")
def simulated(venv, user_model):
    p = run(venv, "simulate", "-q", user_model.name, "--stop", 0.5, "--step", 1e-3, "--rtol", 1e-10,
            "--atol", 1e-12, "--output", "drive.csv")
    assert p.returncode == 0, p.stderr
    return read_csv(venv[3] / "drive.csv")


def test_installed_simulate_of_a_model_importing_dc_motor(simulated):
    w_load, i = steady_state(**PARAMS)
    # tolerance: the solver's rtol 1e-10 plus the decayed transient (< 1e-10 relative at 0.5 s)
    assert simulated["omega_load"][-1] == pytest.approx(w_load, rel=1e-7)
    assert simulated["i"][-1] == pytest.approx(i, rel=1e-7)


def test_installed_export_fmu_runs_in_fmpy(venv, user_model, simulated):
    fmpy = pytest.importorskip("fmpy")
    from fmpy.validation import validate_fmu

    if shutil.which("gcc") is None:
        pytest.skip("gcc is needed to build FMUs")
    p = run(venv, "export-fmu", "-q", user_model.name, "-o", "drive.fmu")
    assert p.returncode == 0, p.stderr
    fmu = venv[3] / "drive.fmu"
    assert validate_fmu(str(fmu)) == []
    res = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=0.5, output_interval=1e-3)
    assert len(res) == len(simulated["time"])
    # the FMU's embedded Dormand-Prince (its default tolerances) against bondgraph simulate at
    # rtol 1e-10: 1e-4 of the signal's peak over the whole run, and the analytic steady state
    for name, exact in zip(("omega_load", "i"), steady_state(**PARAMS)):
        ref = simulated[name]
        peak = max(abs(v) for v in ref)
        assert max(abs(a - b) for a, b in zip(res[name], ref)) < 1e-4 * peak, name
        assert res[name][-1] == pytest.approx(exact, rel=1e-4)


@pytest.mark.slow  # about 14 s of CPU: the finger is derived and compiled from scratch
def test_installed_crosscheck(venv):
    # the bundled finger (robots/finger.bg, library/*.bg, library/data/finger.json) against the
    # Lagrange reference; the closed-loop run is left to tests/test_finger_crosscheck.py
    p = run(venv, "crosscheck", "-q", "--points", 50, "--no-closed-loop")
    assert p.returncode == 0, p.stderr
    got = dict(re.findall(r"^\s+(.+?): (\S+)$", p.stdout, re.M))
    # pointwise: the two models agree to round-off (1e-9); open loop: thesis 1e-4 rad
    for key in ("pointwise qdd_rel", "pointwise mass_matrix_rel", "pointwise gravity_rel"):
        assert float(got[key]) < 1e-9, p.stdout
    assert float(got["open-loop max |q - q_d| [rad]"]) < 1e-4, p.stdout


# ------------------------------------------------- README and CI in step
def _code_blocks_after(text: str, heading_words: str) -> list[str]:
    i = text.index(heading_words)
    return re.findall(r"```sh\n(.*?)\n```", text[i:], re.S)


def test_readme_test_command_is_what_ci_runs():
    readme = (CLONE / "README.md").read_text()
    ci = (CLONE / ".ci" / "run").read_text()
    install = _code_blocks_after(readme, "Install and run the main job")[0].strip()
    tests = _code_blocks_after(readme, "Run the tests")[0].strip()
    ci_lines = [ln.strip() for ln in ci.splitlines()]
    assert install in ci_lines, f"the README's set-up command is not in .ci/run: {install}"
    assert tests in ci_lines, f"the README's test command is not in .ci/run: {tests}"
    assert "tests/run_installed.py" in tests and "pip install" in tests

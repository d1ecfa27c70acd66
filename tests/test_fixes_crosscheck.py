"""`bondgraph crosscheck` on a model that lacks a signal of the contract.

The cross-checks need fixed input and output names (the finger: tau1..n,
q1..n, w1..n; the robots: tau_<j>, q_<j>, w_<j>, ...).  A model without one
of them is a user error: a located ``file:line:col: error:`` at the model's
declaration, naming what is missing, what the command expects and what the
model has, exit 1, no traceback -- and before the equations are derived.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from bondgraph.cli import main
from bondgraph.errors import SimulationError
from bondgraph.robot_crosscheck import RobotMap, check_contract, chain_contract

ROOT = Path(__file__).resolve().parents[1]


def _finger_without(tmp_path, drop: str, rename: str | None = None) -> Path:
    """robots/finger.bg outside the clone, with the output ``drop`` renamed or removed."""
    text = (ROOT / "robots" / "finger.bg").read_text()
    text = text.replace('"../library/', f'"{(ROOT / "library").as_posix()}/')
    line = next(ln for ln in text.splitlines() if re.match(rf"\s*output {drop} ", ln))
    text = text.replace(line, line.replace(f"output {drop} ", f"output {rename} ") if rename else "")
    path = tmp_path / "my_finger.bg"
    path.write_text(text)
    return path


def _decl(path: Path) -> str:
    """file:line:col of the model's name in its declaration."""
    for k, ln in enumerate(path.read_text().splitlines(), 1):
        if ln.startswith("model "):
            return f"{path}:{k}:{ln.index(ln.split()[1]) + 1}"
    raise AssertionError("no model block")


def test_finger_missing_output_is_located(tmp_path, capsys, monkeypatch):
    path = _finger_without(tmp_path, "q1", rename="qq1")
    monkeypatch.chdir(tmp_path)
    # equations must not even be derived: the check comes first
    import bondgraph.cli as cli
    monkeypatch.setattr(cli, "_compile", lambda *a: pytest.fail("compiled before checking the contract"))
    assert main(["crosscheck", "-q", str(path), "--points", "3", "--no-closed-loop"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"{_decl(path)}: error: model 'FingerRobot' has no output 'q1'" in err
    assert "did you mean 'qq1'?" in err
    assert "outputs q1..q4, w1..w4" in err            # what it expects
    assert "outputs qq1, q2, q3, q4, w1" in err       # what the model has
    assert "model FingerRobot" in err and "^" in err  # the quoted line and caret


def test_finger_removed_output_suggests_the_part_output(tmp_path, capsys):
    path = _finger_without(tmp_path, "w3")
    assert main(["crosscheck", "-q", str(path), "--points", "3", "--no-closed-loop"]) == 1
    err = capsys.readouterr().err
    assert f"{_decl(path)}: error: model 'FingerRobot' has no output 'w3'" in err
    assert "`output w3 [rad/s] = finger.w[3]`" in err


def test_robot_missing_signals_are_listed(tmp_path, capsys):
    path = tmp_path / "rc.bg"
    path.write_text((ROOT / "tests" / "cli_models" / "rc.bg").read_text())
    assert main(["crosscheck", "-q", "--robot", "upper_body", str(path), "--points", "3"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"{_decl(path)}: error: model 'RC' has no inputs tau_w1..tau_w2, tau_r1..tau_r7, tau_l1..tau_l7" in err
    assert "has no outputs q_w1..q_w2" in err and "w_l1..w_l7" in err
    assert "The model has inputs U; outputs v_C, i" in err


def test_check_contract_on_a_compiled_system(tmp_path):
    """RobotMap (the Python API) gives the same located error from an EquationSystem."""
    from bondgraph import compile_model, load_model

    path = tmp_path / "rc.bg"
    path.write_text((ROOT / "tests" / "cli_models" / "rc.bg").read_text())
    system = compile_model(load_model(str(path)))
    want_in, want_out = chain_contract(2)
    with pytest.raises(SimulationError) as e:
        check_contract(system, inputs=want_in, outputs=want_out, command="crosscheck", contract="a chain")
    assert str(e.value).startswith(f"{_decl(path)}: error: model 'RC' has no inputs 'tau1', 'tau2'")

    class Ref:  # the reference API RobotMap reads: names only are needed before the check
        coordinate_names = ["q_a"]
        velocity_names = ["w_a"]
        input_names = ["tau_a"]

    with pytest.raises(SimulationError) as e:
        RobotMap(system, Ref(), backend="numpy")
    assert f"{_decl(path)}: error: model 'RC' has no input 'tau_a'" in str(e.value)
    assert "no outputs 'q_a', 'w_a'" in str(e.value)


def test_chain_map_of_the_python_api_gives_the_located_error(tmp_path):
    from bondgraph import compile_model, load_model
    from bondgraph.crosscheck import ChainMap

    path = tmp_path / "rc.bg"
    path.write_text((ROOT / "tests" / "cli_models" / "rc.bg").read_text())
    with pytest.raises(SimulationError) as e:
        ChainMap(compile_model(load_model(str(path))), 1, "numpy")
    assert str(e.value).startswith(f"{_decl(path)}: error: model 'RC' has no outputs 'q1', 'w1'")

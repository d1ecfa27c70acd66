"""Units in the CSV that `bondgraph simulate -o` writes.

Each column with a known unit is named ``name [unit]`` (``time [s]``); a
column without one keeps its bare name.  The file is still one header line
and numbers: csv, numpy.loadtxt and genfromtxt read it.  The numbers are in
the unit the header names (an output declared in mA is in mA).  The same
headers are accepted back by ``--inputs``.  Expected values: the analytic RC
step response v_C = U (1 - exp(-t/RC)), i = U/R exp(-t/RC).
"""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from bondgraph.cli import main

R, C, U = 1000.0, 1e-3, 12.0   # RC = 1 s
MODEL = """model RC {
    param R = 1 kOhm
    param C = 1 mF
    input U [V] = 0 V
    Se src = U
    1  j : electrical
    R  Rr = R
    C  Cc = C init 0
    src -> j
    j -> Rr
    j -> Cc
    output v_C [V] = effort(Cc)
    output i [mA] = flow(j)
    output n = 2 * effort(Cc) / U
}
"""


def _simulate(tmp_path, capsys, *extra):
    model = tmp_path / "rc.bg"
    model.write_text(MODEL)
    out = tmp_path / "rc.csv"
    code = main(["-q", "simulate", str(model), "--stop", "2", "--step", "0.25", "--input", f"U={U}",
                 "--rtol", "1e-10", "--atol", "1e-13", "--backend", "numpy", "-o", str(out), *extra])
    assert code == 0, capsys.readouterr().err
    return out


def test_csv_header_has_units_and_numbers_in_them(tmp_path, capsys):
    out = _simulate(tmp_path, capsys)
    with open(out, newline="") as fh:
        header = next(csv.reader(fh))
    # the state Cc.q is a charge (C); n has no unit (dimensionless): bare name
    assert header == ["time [s]", "Cc.q [C]", "v_C [V]", "i [mA]", "n"]
    data = np.loadtxt(out, delimiter=",", skiprows=1)        # still plain numbers
    t = data[:, 0]
    assert t[-1] == pytest.approx(2.0)
    v_exact = U * (1 - np.exp(-t / (R * C)))
    assert np.max(np.abs(data[:, 2] - v_exact)) < 1e-7                                  # V
    assert np.max(np.abs(data[:, 3] - 1e3 * U / R * np.exp(-t / (R * C)))) < 1e-7       # mA
    assert np.max(np.abs(data[:, 1] - C * v_exact)) < 1e-10                             # C
    named = np.genfromtxt(out, delimiter=",", names=True)     # numpy's named columns read it too
    assert len(named.dtype.names) == 5 and named.shape == (9,)


def test_csv_header_names_only(tmp_path, capsys):
    out = _simulate(tmp_path, capsys, "--csv-header", "names")
    assert out.read_text().splitlines()[0] == "time,Cc.q,v_C,i,n"


def test_a_results_csv_is_an_inputs_table(tmp_path, capsys):
    """`time [s]` and `U [V]` headers are read by --inputs; a non-SI unit is a located error."""
    model = tmp_path / "rc.bg"
    model.write_text(MODEL)
    table = tmp_path / "u.csv"
    table.write_text("time [s],U [V]\n0,0\n10,10\n")  # a ramp U = t
    out = tmp_path / "r.csv"
    code = main(["-q", "simulate", str(model), "--stop", "1", "--step", "0.5", "--inputs", str(table),
                 "--rtol", "1e-10", "--atol", "1e-13", "--backend", "numpy", "-o", str(out)])
    assert code == 0, capsys.readouterr().err
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    t = data[:, 0]
    assert np.max(np.abs(data[:, 2] - (t - (1 - np.exp(-t))))) < 1e-7   # RC response to a unit ramp
    table.write_text("time [s],U [mV]\n0,0\n10,10\n")
    assert main(["-q", "simulate", str(model), "--stop", "1", "--inputs", str(table), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{table}:1:10: error: column 'U [mV]'" in err and "SI units" in err
    assert "Traceback" not in err


def test_to_csv_units_from_the_api(tmp_path):
    from bondgraph.simulate import SimulationResult

    res = SimulationResult(np.array([0.0, 1.0]), {"a,b": np.array([1.0, 2.0]), "x": np.array([3.0, 4.0])},
                           ["x"], ["a,b"], {"units": {"x": "m"}})
    path = tmp_path / "r.csv"
    res.to_csv(path)
    assert path.read_text().splitlines()[0] == 'time,x,"a,b"'
    res.to_csv(path, units=True)
    assert path.read_text().splitlines()[0] == 'time [s],x [m],"a,b"'
    res.info["units"] = {}
    res.to_csv(path, units=True)  # no unit known: time still has its own
    assert path.read_text().splitlines()[0] == 'time [s],x,"a,b"'
    res.to_csv(path, units={"a,b": "N"})
    assert path.read_text().splitlines()[0] == 'time [s],x,"a,b [N]"'
    with open(path, newline="") as fh:
        assert next(csv.reader(fh)) == ["time [s]", "x", "a,b [N]"]
    assert math.isclose(np.loadtxt(path, delimiter=",", skiprows=1)[1, 2], 2.0)

"""``compare`` runs the other controllers when one refuses the configuration at build time.

A cart of our own whose scenario limits the motor's power F v (a quantity that depends on the
input): MPC-DF constrains only quantities affine in the state and refuses it (ConfigurationError),
DF-FF and NMPC-IPOPT take it. The refused controller gets one line (the message and what to do), a
"refused" column in the table, CSV and JSON, and the exit code is 1 as for a diverged run.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.compare import compare

CART = '''
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Quantity, Scenario, Signal


def build():
    x, v, F, m, c = ca.SX.sym("x"), ca.SX.sym("v"), ca.SX.sym("F"), ca.SX.sym("m"), ca.SX.sym("c")
    return FlatSystem(
        name="power_cart",
        states=[Signal(x, "m", "position", (-1.0, 1.0)), Signal(v, "m/s", "speed", (-2.0, 2.0))],
        inputs=[Signal(F, "N", "motor force", (-50.0, 50.0))],
        parameters=[Parameter(m, 2.0, "kg"), Parameter(c, 0.5, "N s/m")],
        dynamics=[v, (F - c * v) / m],
        flat_output=[x],
        output_names=["pos"],
        quantities=[Quantity("power", F * v, "W", "motor power")],
    )


def scenario():
    return Scenario(cost=CostWeights(Q={"x": 1e4, "v": 1.0}, R=1e-2), Ts=0.01, Np=10, duration=0.1,
                    x0={"x": 0.05, "v": 0.0}, road="zero", dfff_bandwidth=5.0, limits={"power": (-1.0, 1.0)})
'''


@pytest.fixture
def cart(tmp_path: Path) -> Path:
    path = tmp_path / "power_cart.py"
    path.write_text(CART)
    return path


def test_compare_keeps_going_past_a_refused_controller(cart):
    lines: list[str] = []
    res = compare(str(cart), ["dfff", "mpc-df", "nmpc-ipopt"], progress=lines.append)
    assert [r.name for r in res.runs] == ["dfff", "nmpc-ipopt"]
    assert [(r.name, r.position, r.error) for r in res.refused] == [("mpc-df", 1, "ConfigurationError")]
    assert "'power'" in res.refused[0].message and "nmpc-ipopt" in res.refused[0].message
    said = [x for x in lines if "mpc-df refused the configuration" in x]
    assert len(said) == 1 and "leave mpc-df out of the controllers" in said[0]
    head = res.table().splitlines()[4].split()
    assert head[2:] == ["dfff", "mpc-df", "nmpc-ipopt"]  # the order asked for
    body = [row.split() for row in res.table().splitlines()[6:]]
    assert body and all("refused" in row for row in body)
    assert [c["controller"] for c in res.as_dict()["controllers"]] == ["dfff", "mpc-df", "nmpc-ipopt"]


def test_cli_prints_writes_and_exits_1(cart, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["compare", "--model", str(cart), "--controllers", "mpc-df,dfff", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 1
    assert captured.out.count("mpc-df refused the configuration (ConfigurationError): limit on quantity 'power'") == 1
    assert captured.err.strip().splitlines()[-1].startswith("flatmpc compare: error: mpc-df refused the configuration")
    rows = list(csv.reader((out / "compare_power_cart_zero.csv").open()))
    assert rows[0][2:] == ["mpc-df", "dfff"] and all(r[2] == "refused" for r in rows[1:])
    doc = json.loads((out / "compare_power_cart_zero.json").read_text())
    assert doc["controllers"][0]["refused"] is True and "power" in doc["controllers"][0]["message"]
    assert (out / "compare_power_cart_zero_trajectories.png").exists()


def test_every_controller_refused_still_reports(cart, tmp_path, capsys):
    out = tmp_path / "none"
    assert main(["compare", "--model", str(cart), "--controllers", "mpc-df", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "refused" in captured.out and "Traceback" not in captured.err
    assert sorted(p.name for p in out.iterdir()) == ["compare_power_cart_zero.csv", "compare_power_cart_zero.json"]


def test_a_refused_option_value_is_still_a_usage_error(cart, capsys):
    code = main(["compare", "--model", str(cart), "--controllers", "dfff,mpc-df", "--set", "dfff.bandwidth=-1"])
    err = capsys.readouterr().err
    assert code == 2 and "dfff refuses the option(s) given (bandwidth=-1)" in err, err

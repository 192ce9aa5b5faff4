"""``flatmpc analyze``: summary, --output, --box, --json, --strict and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flatmpc.cli import main

QUADROTOR = '''
import casadi as ca
from flatmpc.system import FlatSystem, Parameter, Signal


def build():
    x, vx, y, vy, th, w = (ca.SX.sym(n) for n in ("x", "vx", "y", "vy", "th", "w"))
    T, a, g = ca.SX.sym("T"), ca.SX.sym("a"), ca.SX.sym("g")
    return FlatSystem(
        name="quad2d",
        states=[Signal(x, "m"), Signal(vx, "m/s"), Signal(y, "m"), Signal(vy, "m/s"),
                Signal(th, "rad", range=(-0.5, 0.5)), Signal(w, "rad/s")],
        inputs=[Signal(T, "m/s^2", range=(6.0, 14.0)), Signal(a, "rad/s^2")],
        parameters=[Parameter(g, 9.81, "m/s^2")],
        dynamics=[vx, -T * ca.sin(th), vy, T * ca.cos(th) - g, w, a],
        flat_output=[x, y],
    )
'''

UNCONTROLLABLE = '''
import casadi as ca
from flatmpc.system import FlatSystem


def build():
    x1, x2, u = (ca.SX.sym(n) for n in ("x1", "x2", "u"))
    return FlatSystem("stuck", [x1, x2], [u], [u, -x2], [x1])
'''


def test_analyze_quarter_car(loaded_model, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "quarter_car"]) == 0
    out = capsys.readouterr().out
    system = loaded_model("quarter_car").system
    p = dict(zip(system.parameter_names, system.p_default, strict=True))
    assert "static feedback linearizable: yes" in out and "controllability indices (4,)" in out
    assert f"L = zs + {p['mu'] / p['ms']:.6g}*zu" in out
    assert "verdict: flat: the output (L)" in out


def test_analyze_zu_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "quarter_car", "--output", "zu", "--no-derive", "--strict"]) == 0
    out = capsys.readouterr().out
    assert "relative degrees (2,)" in out and "not a flat output" in out
    assert "L = zu is not a flat output" in out and "derive_flatness" not in out


@pytest.mark.slow  # over 4 s: the default run stays within its 3 minutes
def test_analyze_model_file_with_extension(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "quad2d.py"
    path.write_text(QUADROTOR)
    assert main(["analyze", str(path), "--samples", "32"]) == 0
    out = capsys.readouterr().out
    assert "static feedback linearizable: NO" in out and "G_2 is not involutive" in out
    assert "prolonging T 2 times" in out and "(4, 4)" in out
    assert "flat through the dynamic extension {'T': 2}" in out and "dynamic_extension={'T': 2}" in out
    assert "32 Sobol samples" in out


def test_analyze_json_stdout_and_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "quarter_car", "--json", "--no-derive", "--box", "vu=-1:1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["linearizable"] is True and doc["box"]["vu"] == [-1.0, 1.0]
    assert doc["candidate"]["relative_degrees"] == [4] and doc["linear"]["controllability_indices"] == [4]
    target = tmp_path / "a.json"
    assert main(["analyze", "quarter_car", "--no-derive", "--json", str(target)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert json.loads(target.read_text())["system"] == "quarter_car"


def test_analyze_strict_without_flat_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "stuck.py"
    path.write_text(UNCONTROLLABLE)
    assert main(["analyze", str(path)]) == 0
    assert "not controllable" in capsys.readouterr().out
    assert main(["analyze", str(path), "--strict"]) == 1


@pytest.mark.parametrize(("argv", "needle"), [
    (["--box", "nope=0:1"], "unknown signal in box 'nope'"),
    (["--output", "zs + FA"], "does not depend on the inputs"),
    (["--output", "zs +"], "not an expression"),
    (["--output", "zs", "--output", "zu"], "--output once per input"),
])
def test_analyze_bad_input_exits_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "quarter_car", "--no-derive", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flatmpc analyze: error:") and needle in err and err.count("\n") == 1


def test_analyze_bad_box_syntax_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["analyze", "quarter_car", "--box", "zs=0.1:-0.1"])
    assert info.value.code == 2
    assert "expected NAME=LOW:HIGH" in capsys.readouterr().err

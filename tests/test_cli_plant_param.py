"""``--plant-param NAME=VALUE`` on simulate and compare: the plant's parameter differs from the model's
(the controllers keep the model), said in one line; an unknown name, a repeat or a non-number is one
error line with exit 2 before any run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flatmpc.cli import main

MODELS = Path(__file__).with_name("natural_models")
CSTR = str(MODELS / "cstr.py")


def _final_conc(folder: Path) -> float:
    (csv,) = folder.glob("*.csv")
    head, *rows = csv.read_text().splitlines()
    return float(rows[-1].split(",")[head.split(",").index("cA")])


def test_simulate_runs_the_plant_with_the_given_parameter(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """DF-FF on the CSTR holding its initial concentration: a plant with a 20 % faster reaction ends elsewhere
    than the model's own plant, and the run says which parameter differs."""
    args = ["simulate", "--model", CSTR, "--controller", "dfff", "--setpoint", "conc=0.5", "--duration", "20"]
    assert main([*args, "--out", str(tmp_path / "nominal")]) == 0
    nominal_out = capfd.readouterr().out
    assert "plant != model" not in nominal_out
    assert main([*args, "--plant-param", "k0=1.44e9", "--out", str(tmp_path / "faster")]) == 0
    out = capfd.readouterr().out
    assert "plant != model: k0 = 1.44e+09 1/s (model 1.2e+09)" in out
    assert abs(_final_conc(tmp_path / "nominal") - 0.5) < 1e-6
    assert _final_conc(tmp_path / "faster") < 0.5 - 1e-3  # the faster reaction consumes more A
    meta = json.loads(next((tmp_path / "faster").glob("*.json")).read_text())
    assert "1.44e+09" in json.dumps(meta) or "1440000000" in json.dumps(meta)


def test_compare_says_the_plant_differs(capfd: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--model", str(MODELS / "two_actuator_chain.py"), "--controllers", "dfff,lqr",
                 "--duration", "0.2", "--plant-param", "m3=4.4", "--no-plots"]) == 0
    assert "plant != model: m3 = 4.4 kg (model 4); the controllers use the model's values" in capfd.readouterr().out


@pytest.mark.parametrize(("extra", "says"), [
    (["--plant-param", "kX=1"], "unknown parameter of 'cstr' 'kX'; valid:"),
    (["--plant-param", "k0=1", "--plant-param", "k0=2"], "--plant-param k0: given twice"),
    (["--plant-param", "k0=nan"], "expected NAME=VALUE with a finite number"),
])
def test_bad_plant_parameters_are_one_line_and_exit_2(extra: list[str], says: str,
                                                      capfd: pytest.CaptureFixture[str]) -> None:
    try:  # argparse's usage errors leave through SystemExit, the model's through the exit code
        code = main(["simulate", "--model", CSTR, "--controller", "dfff", *extra])
    except SystemExit as exc:
        code = exc.code
    assert code == 2
    err = capfd.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err

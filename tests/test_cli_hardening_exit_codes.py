"""One exit-code policy in every command (flatmpc.cli): 2 for a usage error refused before any work (an
unknown option, a bad value, a missing model, flags that do not go together, an option value a controller
refuses), 1 for a run that failed (here: an output folder that is a file), each one line on stderr named
``flatmpc <command>: error:``."""

from __future__ import annotations

from pathlib import Path

import pytest

from flatmpc.cli import SUBCOMMANDS, main

MISSING = "/nonexistent/flatmpc_model.py"


def _sweep_spec(tmp: Path, model: str) -> str:
    spec = tmp / "spec.toml"
    spec.write_text(f'model = "{model}"\ncontrollers = ["passive"]\nduration = 0.01\n')
    return str(spec)


# command -> {kind: argv}; every command has an unknown option and a bad value, every one that loads a
# model a missing one (reproduce runs the bundled paper's model only)
USAGE = {
    "derive": {"option": ["quarter_car", "--nope"], "value": ["quarter_car", "--samples", "0"],
               "model": [MISSING]},
    "analyze": {"option": ["quarter_car", "--nope"], "value": ["quarter_car", "--box", "zs=1:0"],
                "model": [MISSING]},
    "simulate": {"option": ["--nope"], "value": ["--duration", "-1"], "model": ["--model", MISSING],
                 "flags": ["--transition", "2", "--duration", "0.01"],
                 "memory": ["--controller", "passive", "--duration", "1e9"]},
    "reproduce": {"option": ["--nope"], "value": ["--duration", "abc"]},
    "compare": {"option": ["--nope"], "value": ["--budget", "0"], "model": ["--model", MISSING],
                "flags": ["--controllers", ",", "--duration", "0.01"],
                "memory": ["--controllers", "passive", "--duration", "1e9"]},
    "bench": {"option": ["--nope"], "value": ["--steps", "0"], "model": ["--model", MISSING],
              "flags": ["--horizons", "5,10", "--steps", "2"], "case": ["--controllers", "dfff@box=binding"]},
    "export": {"option": ["quarter_car", "--out", "{tmp}/x", "--nope"],
               "value": ["quarter_car", "--out", "{tmp}/x", "--duration", "0"],
               "model": [MISSING, "--out", "{tmp}/x"],
               "flags": ["quarter_car", "--out", "{tmp}/x", "--check", "--no-replay"]},
    "sweep": {"option": ["{spec}", "--out", "{tmp}/s", "--nope"],
              "value": ["{spec}", "--out", "{tmp}/s", "--workers", "0"],
              "model": ["{missing_spec}", "--out", "{tmp}/s", "--serial", "--no-progress"]},
    "plan": {"option": ["two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "60", "--nope"],
             "value": ["two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "-1"],
             "model": [MISSING, "--from", "h2=10", "--to", "h2=15", "--T", "60"],
             "flags": ["two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "60", "--min-time"]},
}
CASES = [(c, k) for c in USAGE for k in USAGE[c]]

# --set values the controller's options refuse (it builds without them)
SET_VALUES = {
    "simulate": ["--controller", "mpc-df", "--set", "Np=-1", "--duration", "0.01"],
    "compare": ["--controllers", "mpc-df,passive", "--set", "mpc-df.Np=-1", "--duration", "0.01"],
    "export": ["quarter_car", "--out", "{tmp}/x", "--set", "Np=-1"],
    "bench": ["--controllers", "mpc-df@Np=-1", "--steps", "2"],
}

# an output folder that is a file: not a usage error but a run that cannot write (exit 1), in every command
# that writes one
OUTPUTS = {
    "analyze": ["quarter_car", "--no-derive", "--json", "{file}/a.json"],
    "simulate": ["--controller", "passive", "--duration", "0.01", "--out", "{file}"],
    "reproduce": ["--duration", "0.05", "--out", "{file}"],
    "compare": ["--controllers", "passive", "--duration", "0.01", "--out", "{file}"],
    "bench": ["--controllers", "passive", "--steps", "2", "--json", "{file}/b.json"],
    "export": ["quarter_car", "--out", "{file}"],
    "sweep": ["{spec}", "--out", "{file}", "--serial", "--no-progress"],
    "plan": ["two_tank", "--from", "h2=10", "--to", "h2=15", "--T", "60", "--out", "{file}"],
}


def _argv(command: str, argv: list[str], tmp: Path) -> list[str]:
    (tmp / "file").write_text("a file, not a folder")
    fill = {"tmp": str(tmp), "file": str(tmp / "file"), "spec": _sweep_spec(tmp, "quarter_car")}
    if any("{missing_spec}" in a for a in argv):
        (tmp / "m").mkdir(exist_ok=True)
        fill["missing_spec"] = _sweep_spec(tmp / "m", MISSING)
    return [command, *(a.format(**fill) for a in argv)]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        code = int(exc.code)
    return code, capsys.readouterr().err


def test_every_command_is_covered():
    assert set(USAGE) == set(SUBCOMMANDS) and set(OUTPUTS) == set(SUBCOMMANDS) - {"derive"}


@pytest.mark.parametrize(("command", "kind"), CASES, ids=[f"{c}-{k}" for c, k in CASES])
def test_usage_errors_exit_2(command, kind, tmp_path, capsys):
    code, err = _run(_argv(command, USAGE[command][kind], tmp_path), capsys)
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"flatmpc {command}: error: "), err
    assert "Traceback" not in err and not list((tmp_path).glob("x/*")) and not (tmp_path / "s").exists()


@pytest.mark.parametrize("command", sorted(SET_VALUES))
def test_an_option_value_the_controller_refuses_exits_2(command, tmp_path, capsys):
    code, err = _run(_argv(command, SET_VALUES[command], tmp_path), capsys)
    assert code == 2 and err.startswith(f"flatmpc {command}: error: mpc-df refuses the option(s) given (Np=-1)"), err
    assert "MPCDFOptions.Np must be a positive integer" in err and err.count("\n") == 1


@pytest.mark.parametrize("command", sorted(OUTPUTS))
def test_an_output_that_cannot_be_written_exits_1(command, tmp_path, capsys):
    code, err = _run(_argv(command, OUTPUTS[command], tmp_path), capsys)
    assert code == 1, err
    assert err.strip().splitlines()[-1].startswith(f"flatmpc {command}: error: ") and "not a folder" in err, err
    assert (tmp_path / "file").read_text() == "a file, not a folder"

"""Fault injection, console noise: CasADi's own stderr reports ("NaN detected ..." from a Newton map)
stay off the console during a run (kept in the result's metadata), the compiled-code fallback is said
once as a ``note:`` line, and a buffer mode chosen by the user is not called "no compiler".
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc import notes
from flatmpc.compiled.fast import FastFunction

SCRIPT = r'''
import sys
import casadi as ca
import numpy as np
from flatmpc.experiment import Experiment

x, p = ca.SX.sym("x"), ca.SX.sym("p")
newton = ca.rootfinder("newton_map", "newton", ca.Function("g", [x, p], [ca.sqrt(x) - p + x**3]))
exp = Experiment.from_model(sys.argv[1], duration=0.05)
inner = exp.make_controller("passive")


class Noisy:
    """The passive controller, evaluating a Newton map at a NaN point every step (as a map far outside)."""

    def __getattr__(self, name):
        return getattr(inner, name)

    def step(self, t, x, dbar, preview):
        newton(1.0, float("nan"))  # CasADi writes "NaN detected ..." to file descriptor 2
        if t == 0.0:
            print("python-line", file=sys.stderr)
        return inner.step(t, x, dbar, preview)


res = exp.run(Noisy())
print(len(res.metadata.get("casadi_messages", [])))
print(any("NaN detected" in m for m in res.metadata.get("casadi_messages", [])))
'''


def _run(tmp_path: Path, debug: bool) -> subprocess.CompletedProcess[str]:
    model = write_model(tmp_path, MODEL_SRC_NO_D)
    script = tmp_path / "noisy.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "FLATMPC_CACHE_DIR": os.environ.get("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))}
    env.pop("FLATMPC_DEBUG", None)
    if debug:
        env["FLATMPC_DEBUG"] = "1"
    return subprocess.run([sys.executable, str(script), str(model)], capture_output=True, text=True, env=env,
                          timeout=300)


@pytest.mark.slow
def test_casadi_nan_reports_stay_off_the_console(tmp_path: Path) -> None:
    quiet = _run(tmp_path, debug=False)
    assert quiet.returncode == 0, quiet.stderr
    assert "NaN detected" not in quiet.stderr and "CasADi" not in quiet.stderr, quiet.stderr
    assert "python-line" in quiet.stderr  # Python's own stderr is untouched
    count, seen = quiet.stdout.split()
    assert int(count) > 0 and seen == "True"  # kept in the result's metadata
    loud = _run(tmp_path, debug=True)  # FLATMPC_DEBUG: CasADi's messages wanted
    assert "NaN detected" in loud.stderr


def test_nmpc_asks_casadi_for_no_evaluation_warnings(tmp_path: Path) -> None:
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(write_model(tmp_path, MODEL_SRC_NO_D), duration=0.05)
    for name in ("nmpc-ipopt", "nmpc-sqp"):
        assert exp.make_controller(name)._plugin_options()["show_eval_warnings"] is False


def _fn(tag: int) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function(f"console_fn_{tag}", [x], [ca.sin(x[0]) * x[1] + tag], ["x"], ["y"])


def test_compiled_fallback_is_said_once(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                        tmp_path: Path) -> None:
    monkeypatch.setenv("CC", str(tmp_path / "no_such_compiler"))
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    notes.forget()
    fns = [FastFunction(_fn(k), mode="auto") for k in range(3)]
    assert all(f.mode == "buffer" and f.fallback_reason for f in fns)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("note: compiled code unavailable (") and "no_such_compiler" in err[0]


def test_buffer_mode_by_choice_is_not_called_no_compiler(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from flatmpc.compiled.codegen import find_compiler
    from flatmpc.experiment import Experiment

    if find_compiler()[0] is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("FLATMPC_FAST_MODE", "buffer")
    exp = Experiment.from_model(write_model(tmp_path, MODEL_SRC_NO_D), duration=0.05)
    ctrl = exp.make_controller("mpc-df")
    assert ctrl.engine_reason is not None and "no compiler" not in ctrl.engine_reason
    assert "FLATMPC_FAST_MODE=buffer" in ctrl.engine_reason

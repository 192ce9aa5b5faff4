"""Messages a new user met on systems of their own: the engine note names the command-line controller that
takes its advice, the export's replay line counts QP solves (several per step on a nonlinear map), and a failed
``export --check`` of the step with rows names the steps where the recorded Python run left its QP path."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.cli._args import engine_note
from flatmpc.controllers.base import ControllerEvent

LEVER = textwrap.dedent('''
    """Link driven through a lever whose moment arm r cos(theta) vanishes at 90 deg; tanh bearing friction."""
    import math
    import casadi as ca
    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.references import Setpoint

    def build():
        th, w, F, Td = ca.SX.sym("theta"), ca.SX.sym("w"), ca.SX.sym("F"), ca.SX.sym("Td")
        J, r, mgl, b, Tc, ws = (ca.SX.sym(n) for n in ("J", "r", "mgl", "b", "Tc", "ws"))
        return FlatSystem(
            name="lever_link",
            states=[Signal(th, "rad", "link angle", (-0.5, 1.8)), Signal(w, "rad/s", "link speed", (-10, 10))],
            inputs=[Signal(F, "N", "actuator force", (-400, 400))],
            disturbances=[Signal(Td, "N m", "load torque", (-0.5, 0.5))],
            parameters=[Parameter(J, 0.05, "kg m^2"), Parameter(r, 0.1, "m"), Parameter(mgl, 1.962, "N m"),
                        Parameter(b, 0.01, "N m s/rad"), Parameter(Tc, 0.3, "N m"), Parameter(ws, 0.02, "rad/s")],
            dynamics=[w, (r * ca.cos(th) * F - mgl * ca.sin(th) - b * w - Tc * ca.tanh(w / ws) + Td) / J],
            flat_output=[th], output_names=["angle"])

    def scenario():
        return Scenario(cost=CostWeights(Q={"theta": 1e4, "w": 4.0}, R=2.5e-5), Ts=0.01, Np=10, duration=0.3,
                        x0={"theta": THETA0, "w": 0.0}, road="zero", dfff_bandwidth=5.0,
                        limits={"F": (-150.0, 150.0)}, reference=Setpoint({"angle": 0.3}))
''')


def _lever(tmp_path: Path, theta0: str) -> str:
    path = tmp_path / "lever_link.py"
    path.write_text(LEVER.replace("THETA0", theta0))
    return str(path)


def test_engine_note_names_the_preview_controller() -> None:
    why = ("the C step with QP rows (input limits, state constraints): disturbance_model='paper' (... "
           "disturbance_model='preview')")
    meta = {"controller_engine": "python", "controller_engine_reason": why}
    note = engine_note("mpc-df", meta)
    assert note is not None and note.endswith("--controller mpc-df-preview (MPC-DF with disturbance_model="
                                              "'preview'), or --set disturbance_model=preview."), note
    # another cause, or the preview controller itself, gets no such hint; a C step no note at all
    other = engine_note("mpc-df", {"controller_engine": "python", "controller_engine_reason": "no C compiler"})
    assert other is not None and "mpc-df-preview" not in other
    assert "--controller" not in (engine_note("mpc-df-preview", meta) or "")
    assert engine_note("mpc-df", {"controller_engine": "c", "controller_engine_reason": None}) is None


def test_fallback_hint_names_the_steps() -> None:
    from flatmpc.cli.export import _python_fallback_hint

    class Fake:
        events = (ControllerEvent(step=0, time=0.0, kind="singular", message="decoupling matrix near singular"),
                  ControllerEvent(step=0, time=0.0, kind="fallback", message="LQR law"),
                  ControllerEvent(step=3, time=0.03, kind="clip", message="u clipped"))

    hint = _python_fallback_hint(Fake())
    assert hint is not None and "step(s) 0 (step 0, singular: decoupling matrix near singular)" in hint, hint

    class Clean:
        events = (ControllerEvent(step=3, time=0.03, kind="clip", message="u clipped"),)

    assert _python_fallback_hint(Clean()) is None


def test_export_counts_qp_solves(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    model = _lever(tmp_path, "1.2")
    assert main(["export", model, "--controller", "mpc-df-preview", "--out", str(tmp_path / "out")]) == 0
    out, _ = capfd.readouterr()
    (line,) = [ln for ln in out.splitlines() if ln.startswith("replay.bin: ")]
    assert "30 steps of the Python controller (" in line and " QP solves, " in line, line
    assert "QP solved on" not in line


@pytest.mark.compiled
@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_failed_check_names_the_singular_start(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    # started at the lever's singular point: the Python step falls back there, the exported C step does not
    from flatmpc.export import compiler_or_reason

    if compiler_or_reason()[0] is None:
        pytest.skip("no C compiler")
    model = _lever(tmp_path, "math.pi / 2")
    rc = main(["export", model, "--controller", "mpc-df-preview", "--out", str(tmp_path / "out"), "--check"])
    out, _ = capfd.readouterr()
    notes = [ln for ln in out.splitlines() if ln.startswith("note: the recorded Python run left its QP path")]
    if rc == 0:  # the replay agreed: no hint is printed
        assert not notes, out
    else:
        assert rc == 1 and len(notes) == 1 and "step(s) 0 (step 0, singular" in notes[0], out

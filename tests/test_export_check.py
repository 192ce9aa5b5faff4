"""flatmpc export --check: the replay reports what it exercised (QP / unconstrained / fallback, active bounds).

A system of our own (hardening spring with damping, linear state map so the C has its
unconstrained fast path, nonlinear input map): at rest (x = 0, no disturbance) every step takes
the unconstrained path and --check says so (warning, exit 0; --require-qp: exit 1); started
away from rest with tight v bounds the replay solves QPs with a bound active, and the counts
agree with the Python controller's. Needs a C compiler (skips with the reason otherwise).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import flatmpc
from flatmpc.cli import main
from flatmpc.export import compare, compiler_or_reason, export_mpc_df, load_library

CC, WHY = compiler_or_reason()
pytestmark = pytest.mark.skipif(CC is None, reason=f"no C compiler, the exported C cannot be built: {WHY}")

MODEL = '''
"""Hardening spring: x1' = x2, m x2' = -k x1 - k3 x1^3 - c x2 + u; flat output x1."""
import casadi as ca
from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal

def build():
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    m, k, k3, c = (ca.SX.sym(n) for n in ("m", "k", "k3", "c"))
    return FlatSystem(
        name="hardening_spring",
        states=[Signal(x1, "m", range=(-2.0, 2.0)), Signal(x2, "m/s", range=(-6.0, 6.0))],
        inputs=[Signal(u, "N", range=(-80.0, 80.0))],
        parameters=[Parameter(m, 1.5, "kg"), Parameter(k, 4.0, "N/m"), Parameter(k3, 6.0, "N/m^3"),
                    Parameter(c, 0.8, "N s/m")],
        dynamics=[x2, (-k * x1 - k3 * x1**3 - c * x2 + u) / m],
        flat_output=[x1],
        output_names=["y"],
    )

def _scenario(x0, v):
    return Scenario(cost=CostWeights(Q={"x1": 100.0, "x2": 1.0}, R=1e-3), v_bounds=(-v, v), Ts=0.01, Np=10,
                    duration=1.5, x0=x0)

def scenario():
    return _scenario({}, 20.0)

def scenarios():
    return {"offset": _scenario({"x1": 0.9, "x2": -0.4}, 4.0)}
'''


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("model") / "hardening_spring.py"
    p.write_text(MODEL)
    return p


def _replay(model: Path, scenario: str | None, out: Path):  # type: ignore[no-untyped-def]
    exp = flatmpc.Experiment.from_model(model, scenario=scenario)
    ctrl = exp.make_controller("mpc-df", solver="daqp")
    res = export_mpc_df(ctrl, out, experiment=exp)
    return res, ctrl, compare(load_library(res), res.recording)


def test_replay_at_rest_takes_no_qp_step(model: Path, tmp_path: Path) -> None:
    res, ctrl, cmp = _replay(model, None, tmp_path / "rest")
    assert res.data.linear and cmp.n_steps == res.recording.n_steps == 150
    assert cmp.n_qp_steps == 0 and cmp.n_unconstrained_steps == 150 == ctrl.n_unconstrained
    assert cmp.n_fallback_steps == 0 and cmp.n_active_bound_steps == 0
    assert np.all(res.recording.v == 0.0)
    assert cmp.coverage() == ("150 steps: QP path on 0, unconstrained path on 150, fallback on 0; "
                              "an active v bound on 0")


def test_replay_with_binding_bounds_counts_qp_and_active_bound_steps(model: Path, tmp_path: Path) -> None:
    res, ctrl, cmp = _replay(model, "offset", tmp_path / "offset")
    rec = res.recording
    assert cmp.max_abs_du <= 1e-9 and cmp.max_rel_dv <= 1e-9
    assert cmp.n_qp_steps == ctrl.n_qp > 0 and cmp.n_unconstrained_steps == ctrl.n_unconstrained > 0
    assert cmp.n_qp_steps + cmp.n_unconstrained_steps + cmp.n_fallback_steps == cmp.n_steps
    # a first move at its bound (Python) is a plan coordinate at a bound (C); later ones may be too
    first_at = np.abs(rec.v[:, 0]) >= 4.0 * (1 - 1e-12)
    assert first_at.sum() > 0 and np.all(cmp.at_bound[first_at])
    # an active bound needs the QP path: the unconstrained path's plan is strictly inside the box here
    assert 0 < cmp.n_active_bound_steps <= cmp.n_qp_steps
    assert not np.any(cmp.at_bound & (cmp.qp_iterations < 0))


@pytest.mark.slow
def test_cli_check_warns_when_no_qp_step_and_require_qp_fails(model: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["export", str(model), "--out", str(tmp_path / "rest"), "--check"])
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = out.splitlines()
    assert ("replay coverage: 150 steps: QP path on 0, unconstrained path on 150, fallback on 0; "
            "an active v bound on 0") in lines
    warn = [s for s in lines if s.startswith("warning:")]
    assert len(warn) == 1 and "no QP step" in warn[0] and "at rest" in warn[0] and "disturbance" in warn[0]
    assert main(["export", str(model), "--out", str(tmp_path / "rest2"), "--check", "--require-qp"]) == 1
    assert "FAIL: --require-qp" in capsys.readouterr().out
    # moving but inside loose bounds: the hint gives --set bounds below the run's max |v|
    rc = main(["export", str(model), "--scenario", "offset", "--set", "v_min=-1e4", "--set", "v_max=1e4",
               "--out", str(tmp_path / "loose"), "--check"])
    out = capsys.readouterr().out
    warn = [s for s in out.splitlines() if s.startswith("warning:")]
    assert rc == 0 and len(warn) == 1 and "--set v_max=" in warn[0], out
    # the suggested bounds do give QP steps
    v_max = float(warn[0].split("--set v_max=")[1].split()[0])
    assert main(["export", str(model), "--scenario", "offset", "--set", f"v_min={-v_max}", "--set", f"v_max={v_max}",
                 "--out", str(tmp_path / "tight"), "--check", "--require-qp"]) == 0
    out = capsys.readouterr().out
    assert not [s for s in out.splitlines() if s.startswith("warning:")] and "PASS" in out
    cov = next(s for s in out.splitlines() if s.startswith("replay coverage:"))
    assert "QP path on 0," not in cov and "an active v bound on 0" not in cov, cov


def test_cli_x0_starts_the_recorded_run_there(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``flatmpc export --x0 NAME=VALUE`` records the replay from that state (the others at the scenario's x0),
    as simulate's ``--x0`` does: a run at rest can be given an initial offset without a scenario of its own."""
    from flatmpc.export.replay import read_replay

    out = tmp_path / "x0"
    assert main(["export", "quarter_car", "--out", str(out), "--duration", "0.05", "--x0", "zs=0.01"]) == 0
    rec = read_replay(out / "replay.bin")
    assert rec.x[0, 0] == pytest.approx(0.01) and np.all(rec.x[0, 1:] == 0.0)
    assert "at rest" not in capsys.readouterr().out

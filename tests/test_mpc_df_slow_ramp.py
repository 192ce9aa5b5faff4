"""MPC-DF's u-held prediction on the plant's own samples under a disturbance that moves (a demand ramp).

The plant's samples along the plan (``controllers/mpc_df/plan_sample.py``) take u_i = input_map(x_i, v_i,
dbar_i), whose d' term compensates the disturbance's rate. A sample that held d at its start value while u_i
compensated its rate predicted the plant wrongly for as long as d' lasted: on a tank of our own (a lagging
pump, Torricelli outflow, an extra draw ramping by 0.1 m^3/s over 20-60 s) MPC-DF's closed-loop cost was
1.22-1.32 times NMPC-IPOPT's with both previewing the ramp, and 77-123 times NMPC's without the preview on
either side (the held dbar's d' in every stage's input, d never moving). The samples now see the disturbance move inside
each sample (the preview's Hermite polynomial; without the preview the first sample's Taylor polynomial,
held from its end on), and the C step (paper model) equals the Python step on it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.compare import compare
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel
from flatmpc.references import Setpoint

A_, C_, K_, TAU_ = 1.0, 0.5, 0.01, 2.0
"""Tank area [m^2], outflow coefficient [m^2.5/s], pump displacement [m^3/rad], pump lag [s]."""


def _tank() -> FlatSystem:
    """h' = (k w - c sqrt(h) - d) / A, w' = (u - w) / tau; flat output the level h (a nonlinear state map:
    w = (A h' + c sqrt(h) + d) / k; the input map reads d')."""
    h, w, u, d = ca.SX.sym("h"), ca.SX.sym("w"), ca.SX.sym("u"), ca.SX.sym("d")
    A, c, k, tau = (ca.SX.sym(n) for n in ("A", "c", "k", "tau"))
    return FlatSystem(
        name="pump_tank",
        description="tank fed by a lagging pump, Torricelli outflow, an extra draw d",
        states=[Signal(h, "m", "level", (0.3, 2.0)), Signal(w, "rad/s", "pump speed", (0.0, 150.0))],
        inputs=[Signal(u, "rad/s", "speed command", (0.0, 200.0), limits=(0.0, 90.0))],
        disturbances=[Signal(d, "m^3/s", "extra draw", (-0.2, 0.3))],
        parameters=[Parameter(A, A_, "m^2", "tank area", positive=True),
                    Parameter(c, C_, "m^2.5/s", "outflow coefficient", positive=True),
                    Parameter(k, K_, "m^3/rad", "pump displacement", positive=True),
                    Parameter(tau, TAU_, "s", "pump lag", positive=True)],
        dynamics=[(k * w - c * ca.sqrt(h) - d) / A, (u - w) / tau],
        flat_output=[h],
        output_names=["level"],
    )


def _scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"h": 1.0 / 0.01**2, "w": 1.0 / 20.0**2}, R=1.0 / 0.002**2),
        Ts=0.5, Np=20, duration=60.0, x0={"h": 1.0, "w": C_ / K_}, road="zero",
        reference=Setpoint({"level": 1.0}), description="hold the level at 1 m",
    )


class _Ramp:
    """An extra draw rising by ``amp`` [m^3/s] over ``T`` [s] from ``t0`` [s] (a quintic smoothstep)."""

    name = "draw_ramp"
    nd = 1
    max_order = 3

    def __init__(self, t0: float = 5.0, T: float = 20.0, amp: float = 0.1) -> None:
        self.t0, self.T, self.amp = t0, T, amp

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        s = np.clip((t - self.t0) / self.T, 0.0, 1.0)
        inside = (t > self.t0) & (t < self.t0 + self.T)
        p = [10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / self.T,
             (60 * s - 180 * s**2 + 120 * s**3) / self.T**2, (60 - 360 * s + 360 * s**2) / self.T**3]
        out = np.zeros((t.size, order + 1, 1))
        for j in range(order + 1):
            out[:, j, 0] = self.amp * (p[j] if j == 0 else np.where(inside, p[j], 0.0))
        return out


def _model() -> LoadedModel:
    return LoadedModel("pump_tank", Path(__file__), _tank(), _scenario(), sys.modules[__name__])


def _costs(overrides: dict, T: float = 20.0, duration: float = 60.0) -> dict[str, float]:
    cmp = compare(_model(), ["mpc-df", "nmpc-ipopt"], road=_Ramp(T=T), duration=duration, overrides=overrides)
    return {r.name: r.cost for r in cmp.runs}


def test_with_the_preview_the_ramps_cost_is_nmpcs() -> None:
    """Both previewing the 20 s ramp: MPC-DF's J equals NMPC-IPOPT's to 1e-3 (measured 6.79981 and 6.79981; with
    d held inside each sample 8.96, 1.32 times). The input limits put the step on the plan's iterations and
    samples."""
    J = _costs({"mpc-df": {"disturbance_model": "preview", "engine": "python"}})
    assert abs(J["mpc-df"] / J["nmpc-ipopt"] - 1.0) <= 1e-3, J


def test_without_the_preview_the_samples_do_not_wind_up_the_pump() -> None:
    """Neither previewing: MPC-DF's paper model holds dbar over the horizon, NMPC extrapolates it (Taylor), so
    the costs differ by the models (measured 13.6 against 9.51); the samples' prediction must not add to that:
    its J is at most that of the chain's prediction alone (``hold_update_tol=None``, no samples: 16.9; with the
    held dbar's d' in every sample's input and d held, 833, 88 times NMPC's)."""
    paper = {"disturbance_model": "paper", "engine": "python"}
    nm = {"preview": False}
    J = _costs({"mpc-df": paper, "nmpc-ipopt": nm})
    J_chain = _costs({"mpc-df": {**paper, "hold_update_tol": None}, "nmpc-ipopt": nm})
    assert J["mpc-df"] <= J_chain["mpc-df"], (J, J_chain)
    assert J["mpc-df"] <= 2.0 * J["nmpc-ipopt"], J


needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # its C step's compile: about 10 s
def test_the_c_step_equals_the_python_step_under_the_ramp() -> None:
    """The paper model's C step (the samples' dbar from ``dhold``) fed the Python step's states under the ramp,
    the pump's command on its 60.2 rad/s limit while the draw rises: u and the plan equal to 1e-9, the same QP
    solves."""
    from test_mpc_df_c_engine_nonlinear import _lockstep

    exp = Experiment.from_model(_model(), road=_Ramp(T=10.0, amp=0.1), duration=30.0, limits={"u": (0.0, 60.2)})
    cp, cc, r = _lockstep(exp)
    assert cc.engine == "c" and cc._engine.nonlinear and cp.engine == "python"
    assert r["du"] <= 1e-9 and r["dplan"] <= 1e-9, r
    assert r["qp"][0] == r["qp"][1]
    u = np.array([np.asarray(a) for a in r["u_python"]]).reshape(-1)
    assert np.sum(np.isclose(u, 60.2, rtol=0.0, atol=1e-9)) >= 3, u.max()
    d = np.asarray(cp._plan_sample.hold_map)
    assert d[0, 1] == pytest.approx(exp.scenario.Ts)  # d + d' Ts: the first sample's end


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # an export's compile: over 10 s
def test_the_exported_step_replays_the_python_step_under_the_ramp(tmp_path: Path) -> None:
    """``flatmpc export`` of the same paper-model step (``dhold`` among its data): the exported C replays the
    Python step's closed loop under the ramp, u and plan within the export's tolerance, the same status and
    QP solves, the pump on its limit."""
    from flatmpc.cgen.render_rows import rows_tolerance
    from flatmpc.export import compare_rows, export_mpc_df, load_library

    exp = Experiment.from_model(_model(), road=_Ramp(T=10.0, amp=0.1), duration=30.0, limits={"u": (0.0, 60.2)},
                                command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "tank", experiment=exp)
    assert "dhold" in res.data.fields and np.any(res.data.fields["dhold"] != 0.0)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol = float(rows_tolerance(res.data)[0])
    assert cmp.max_rel_u <= tol and cmp.max_rel_plan <= tol, (cmp.max_rel_u, cmp.max_rel_plan, tol)
    assert cmp.n_status_mismatches == 0 and int(cmp.solves.sum()) == c.n_qp
    assert np.sum(np.isclose(res.recording.u, 60.2, rtol=0.0, atol=1e-9)) >= 3

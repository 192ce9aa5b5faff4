"""MPC-DF's safeguards: the all-soft recovery, the flat chain's LQR fallback, the plant's LQR at a singular point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import flatmpc.controllers.mpc_df.recovery as recovery
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df import StateConstraint, iterated, make_mpc_df
from flatmpc.controllers.mpc_df.safeguard import fallback_laws
from flatmpc.experiment import Experiment
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import load_model

MAGLEV = str(Path(__file__).with_name("natural_models") / "maglev.py")


def test_maglev_from_a_near_zero_coil_current_is_lifted_as_nmpc_lifts_it() -> None:
    """The decoupling vanishes at i = 0: at 1 mA the first plan (v_ref) has no state in the maps (the ball
    falls, the magnet would have to push); the iterations start from the flat LQR law's plan instead, any
    safeguard acts at the singular start only, and the ball is lifted."""
    exp = Experiment.from_model(MAGLEV, scenario="coil_start")
    res = {name: exp.run(name) for name in ("mpc-df", "nmpc-ipopt")}
    gap = {k: float(r.x[-1, 0]) for k, r in res.items()}
    assert abs(gap["mpc-df"] - 0.01) < 0.1 * 0.01 and abs(gap["nmpc-ipopt"] - 0.01) < 0.1 * 0.01, gap
    guarded = [e for e in res["mpc-df"].events if e.kind in ("soft_recovery", "fallback")]
    assert all(e.step == 0 for e in guarded), guarded  # the safeguards act at the singular start only
    assert np.all(res["mpc-df"].u >= 0.0) and np.all(res["mpc-df"].u <= 30.0)


def test_without_a_plan_and_a_recovery_the_flat_lqr_law_is_applied(monkeypatch) -> None:
    loaded = load_model("quarter_car")
    system, sc = loaded.system, loaded.scenario
    maps = derive_flatness(system)
    cons = (StateConstraint({"zs": 1.0, "zu": -1.0}, 0.5, 0.6, "suspension_travel"),)
    c = make_mpc_df(system, maps, sc, state_constraints=cons)
    monkeypatch.setattr(recovery, "recovery_solve", lambda ctrl, qp: (None, ""))
    x = np.array([0.01, 0.1, -0.005, 0.0])
    u = c.step(0.0, x, np.zeros(maps.n_dbar), np.zeros((0, maps.n_dbar)))
    assert c.last_status == StepStatus.FALLBACK and np.all(np.isfinite(u))
    assert c.events[-1].kind == "fallback" and "flat chain's LQR law" in c.events[-1].message
    K = c._laws.K_z
    expect = np.clip(-K @ (c.ws.z - c._z_eq), c.v_min, c.v_max)
    assert np.allclose(c.last_v, expect, rtol=1e-12, atol=0.0)
    assert np.max(np.abs(np.linalg.eigvals(c.Ad - c.Bd @ K))) < 1.0  # a stabilizing gain of the chain


def test_the_plant_law_moves_a_state_the_input_map_cannot() -> None:
    """At zero coil current the input map has no value; the plant's LQR at the operating point drives
    the current up (a positive voltage), where holding the last input (0 V) would leave it at zero."""
    exp = Experiment.from_model(MAGLEV)
    system, maps = exp.system, exp.maps
    c = exp.make_controller("mpc-df")
    laws = c._laws
    assert laws.K_x is not None
    x = np.array([0.012, 0.0, 0.0])
    u = np.zeros(1)
    assert laws.physical_u(x, u) and u[0] > 0.0
    x_eq = laws.x_eq
    assert x_eq[2] > 0.2  # the operating point's current, inside the verified range
    again = fallback_laws(system, maps, c.Q, c.R, c.options.Ts, c.S, c.Ad, c.Bd, x_eq, c.p, c.u_min, c.u_max)
    assert np.allclose(again.K_x, laws.K_x)  # a pure function of the frozen inputs


@pytest.mark.parametrize("Np", [10, 50])
def test_a_first_plan_without_a_state_starts_the_iterations_from_the_flat_law_plan(Np) -> None:
    """At 1 mA the chain under v_ref (and, at Np = 50, the shifted plan for the first 14 steps) leaves the maps'
    domain over the horizon: without a start inside it every such step was a fallback. From the flat LQR law's
    plan, rolled out over the horizon, the QP solves every step."""
    exp = Experiment.from_model(MAGLEV, scenario="coil_start", duration=0.06)
    c = exp.make_controller("mpc-df", Np=Np)
    V = iterated._law_plan(c, c.ws.z)
    assert V is not None and V.shape == (c.NU,) and np.all(V >= c.v_min[0]) and np.all(V <= c.v_max[0])
    r = exp.run(c)
    assert c.n_fallbacks == 0 and not [e for e in r.events if e.kind == "fallback"]
    assert c.n_qp >= r.n_steps  # every step's QP was solved (no step left to a safeguard)

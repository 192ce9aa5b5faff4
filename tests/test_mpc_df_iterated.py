"""MPC-DF's iterated linearization of a nonlinear state map along the plan (``linearization="plan"``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.controllers.mpc_df.iterated import PlanLinearization
from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.experiment import Experiment

MODELS = Path(__file__).with_name("natural_models")


@pytest.fixture(scope="module")
def motor() -> Experiment:
    return Experiment.from_model(str(MODELS / "tanh_motor.py"), scenario="speed_limit", duration=0.6)


def test_plan_linearization_matches_the_pointwise_maps(motor: Experiment) -> None:
    maps, p = motor.maps, motor.system.p_default
    Np = 7
    lin = PlanLinearization(maps, Np, p, "buffer")
    rng = np.random.default_rng(3)
    Z = rng.uniform(-1.0, 1.0, size=(Np, maps.nz)) * np.array([1.0, 5.0, 50.0])
    D = rng.uniform(-0.01, 0.01, size=(Np, maps.n_dbar))
    X, S3 = lin(Z, D)
    Dr3 = lin.dr()
    for i in range(Np):
        x, S, Dr = (np.asarray(a, dtype=float) for a in maps.from_flat_linearization(Z[i], D[i], p))
        np.testing.assert_allclose(X[i], x.reshape(-1), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(S3[i], S, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(Dr3[i], Dr.reshape(S.shape[0], -1), rtol=1e-13, atol=1e-13)


def test_a_soft_speed_limit_holds_where_one_linearization_does_not(motor: Experiment) -> None:
    """tanh friction, a soft |w| <= 8 rad/s limit, u held: linearized along the plan (with the held-u
    feedback per stage) the limit holds and the angle arrives; linearized at the measured state once,
    the prediction misses both (measured: |w| up to 13.7 rad/s, the angle stuck near 0.06 rad of 4)."""
    out = {}
    for lin in ("plan", "state"):
        c = motor.make_controller("mpc-df", Np=20, linearization=lin)
        r = motor.run(c)
        out[lin] = (float(np.max(np.abs(r.x[:, 1]))), float(r.x[-1, 0]), c)
    w_plan, th_plan, c = out["plan"]
    # u held: the chain's iterations, then the plant's samples' (.plan_sample), each within the budget
    assert c.linearization == "plan" and 1 <= c.n_iterations / 120 <= 2 * c.options.linearization_iterations
    assert w_plan <= 8.0 + 1e-3 and abs(th_plan - 4.0) < 0.1, out
    assert out["state"][0] > 9.0 and abs(out["state"][1] - 4.0) > 1.0, out


def test_iterations_converge_to_a_fixed_point(motor: Experiment) -> None:
    """With a large budget and a tight tolerance the iterations stop by the convergence test (the plan no
    longer moves under re-linearization: a fixed point) before the budget, and reproducibly."""
    c = motor.make_controller("mpc-df", Np=10, linearization="plan", linearization_iterations=30,
                              linearization_tol=1e-10)
    x = np.array([1.0, 6.0, 0.5])
    nb = c.n_dbar
    c.step(0.0, x, np.zeros(nb), np.zeros((c.n_preview, nb)))
    assert 2 <= c.last_iterations < 30, c.last_iterations
    first = c.ws.plan.copy()
    c2 = motor.make_controller("mpc-df", Np=10, linearization="plan", linearization_iterations=30,
                               linearization_tol=1e-10)
    c2.step(0.0, x, np.zeros(nb), np.zeros((c2.n_preview, nb)))
    np.testing.assert_allclose(c2.ws.plan, first, rtol=1e-9, atol=1e-9 * np.max(np.abs(first)))


def test_options_are_checked(motor: Experiment) -> None:
    with pytest.raises(UnknownOptionError, match="plan"):
        motor.make_controller("mpc-df", linearization="stages")
    with pytest.raises(ConfigurationError, match="linearization_iterations"):
        motor.make_controller("mpc-df", linearization_iterations=0)


@pytest.mark.slow
def test_an_arrhenius_reactor_under_a_binding_coolant_limit_costs_what_nmpc_costs() -> None:
    """The CSTR of our own (Arrhenius rate, coolant limit binding during a planned change), Np = 20:
    linearized along the plan MPC-DF's closed-loop cost is within 10 % of NMPC-IPOPT's (measured 0.998x);
    linearized once per step at the measured state it was 2.0x."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from limits_acceptance import _flat_v

    from flatmpc.metrics import closed_loop_cost

    exp = Experiment.from_model(str(MODELS / "cstr.py"))
    sc, system = exp.scenario, exp.system

    def cost(r) -> float:
        return float(closed_loop_cost(r, sc.cost.Q_matrix(system.state_names) + 0.0, sc.cost.R_matrix(system.nu),
                                      v=_flat_v(exp.maps, r), reference=sc.reference, maps=exp.maps))

    J = {name: cost(exp.run(name, Np=20)) for name in ("mpc-df", "nmpc-ipopt")}
    J["state"] = cost(exp.run("mpc-df", Np=20, linearization="state"))
    assert J["mpc-df"] <= 1.10 * J["nmpc-ipopt"], J
    assert J["state"] > 1.5 * J["nmpc-ipopt"], J  # what the one-point linearization costs here


def test_a_plan_without_a_state_is_named_in_the_fallbacks_reason() -> None:
    """The maglev (the coil cannot push): a plan whose chain asks for an acceleration beyond gravity has no
    state in the maps; the reason names the plan, the first stage without a state and the maps' box. A plan the
    maps hold gives no reason (None: the generic message)."""
    from dataclasses import replace

    from flatmpc.controllers.mpc_df.iterated import no_state_reason

    exp = Experiment.from_model(str(MODELS / "maglev.py"), scenario="coil_start", duration=0.02)
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    c = exp.make_controller("mpc-df", engine="python")
    x, d = np.array([0.012, 0.0, 0.9]), np.zeros(c.n_dbar)
    c.step(0.0, x, d, np.zeros((c.Np, c.n_dbar)))
    assert no_state_reason(c, x, d) is None
    c.ws.plan[:] = 1e3  # v = x''' [m/s^3] pushing up: past stage 6 the coil would have to push
    why = no_state_reason(c, x, d)
    assert why is not None and why.startswith("the shifted previous plan leaves the state map's domain: at stage ")
    assert "of 10" in why and "x in [0.004, 0.02]" in why and "soft state limit" in why

"""The inverse's tearing (flatmpc.flatness.inverse): an equation is solved for an unknown it holds linearly only
where that unknown carries a fair share of the equation's sensitivity over the box (TEAR_TOL).

Our two cross-coupled junctions (tests/natural_models/junction_pair.py: collector currents
Is exp(V / VT) + gm V_other, gm weak) are a true flat output. Torn for V2 through gm, the state map's scalar
equation in V1 was steeper than double precision resolves and from_flat failed on 77 % of the samples; the
block is now solved as one (Newton homotopy on both voltages) and the derivation verifies. A well-conditioned
tear is still taken (an explicit state map stays one SX expression).
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.flatness import derive_flatness
from flatmpc.flatness.inverse import TEAR_TOL, solve_equations
from flatmpc.model_loader import load_model

MODELS = Path(__file__).with_name("natural_models")


def test_the_junction_pair_derives_and_verifies() -> None:
    s = load_model(str(MODELS / "junction_pair.py")).system
    maps = derive_flatness(s)
    assert maps.verification.passed, maps.verification.message
    assert "Newton homotopy (V1, V2)" in maps.state_map_note and "scalar Newton" not in maps.state_map_note
    # round trips well inside the box, seven decades of current apart
    rng = np.random.default_rng(3)
    x = np.column_stack([0.45 + 0.25 * rng.random(20), 0.45 + 0.25 * rng.random(20)])
    for xi in x:
        z = np.asarray(maps.to_flat(xi, [], s.p_default), dtype=float).ravel()
        back = np.asarray(maps.from_flat(z, [], s.p_default), dtype=float).ravel()
        assert np.max(np.abs(back - xi)) <= 1e-8, (xi, back)


def _pair(coupling: float) -> tuple[ca.SX, ca.SX, ca.SX]:
    """R(w) = [exp(w0) + coupling w1 - z0, exp(w1) + coupling w0 - z1] over w in [0, 10]^2."""
    w, z = ca.SX.sym("w", 2), ca.SX.sym("z", 2)
    R = ca.vertcat(ca.exp(w[0]) + coupling * w[1] - z[0], ca.exp(w[1]) + coupling * w[0] - z[1])
    return R, w, z


def test_a_weak_linear_coupling_is_not_torn() -> None:
    lo, hi, nom = np.zeros(2), np.full(2, 10.0), np.full(2, 5.0)
    R, w, z = _pair(1e-6)  # the coupling's share: 1e-6 / e^10 per unit of w, far below TEAR_TOL
    inv = solve_equations(R, w, [z], ["z"], lo, hi, nom, "weak", "w", arg_values=[np.array([1.0, 1.0])])
    assert inv.blocks == ("Newton homotopy (w_0, w_1)",), inv.blocks
    w_true = np.array([9.0, 0.5])
    zt = np.array([np.exp(9.0) + 1e-6 * 0.5, np.exp(0.5) + 1e-6 * 9.0])
    assert np.max(np.abs(np.asarray(inv.function(zt), dtype=float).ravel() - w_true)) <= 1e-9
    # without the values to judge by, every tear is taken (as before)
    torn = solve_equations(R, w, [z], ["z"], lo, hi, nom, "weak", "w")
    assert any(b.startswith("scalar Newton") for b in torn.blocks), torn.blocks


def test_a_well_conditioned_tear_is_taken() -> None:
    lo, hi, nom = np.zeros(2), np.full(2, 2.0), np.ones(2)
    w, z = ca.SX.sym("w", 2), ca.SX.sym("z", 2)
    R = ca.vertcat(3.0 * w[1] + ca.sin(w[0]) - z[0], ca.exp(w[0]) + w[1] - z[1])  # w1 carries most of eq 0
    inv = solve_equations(R, w, [z], ["z"], lo, hi, nom, "tear", "w", arg_values=[np.zeros(2)])
    assert inv.explicit and "linear w_1" in inv.blocks, inv.blocks
    assert 0.0 < TEAR_TOL < 1.0


def test_mpc_df_takes_the_junction_pair_to_its_setpoint() -> None:
    """The closed loop through the homotopy's state map: both currents at their setpoints (0.2 mA, 1 mA) with the
    drives within [0, 1] mA, no fallback, the same cost as NMPC's to 0.1 %."""
    from flatmpc.bench.cost import run_cost
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(str(MODELS / "junction_pair.py"))
    c = exp.make_controller("mpc-df")
    r = exp.run(c)
    s = exp.system
    y = np.array([np.asarray(exp.maps.to_flat(x, [], s.p_default), dtype=float).ravel() for x in r.x[-5:]])
    assert np.max(np.abs(y - [2e-4, 1e-3]) / [2e-4, 1e-3]) <= 1e-3, y
    assert c.n_fallbacks == 0 and np.all(r.u >= -1e-12) and np.all(r.u <= 1e-3 + 1e-12)
    J, J_nmpc = run_cost(exp, r), run_cost(exp, exp.run("nmpc-ipopt"))
    assert abs(J - J_nmpc) <= 1e-3 * J_nmpc, (J, J_nmpc)

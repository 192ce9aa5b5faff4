"""The samples' iterations' early stop (controllers/mpc_df/iterated.py ``_next_settles``): an iteration whose whole QP
step lowered the merit ends the iterations when the next step, estimated from this one's contraction (the samples'
miss of their linearization over their move, per state, times the plan's move), is within the tolerance.

Map layer: constructed samples with a known miss. Closed loop: the maglev switched on at 1 mA (its coil limit
binding), where the steps continuing a converged plan confirm it with a second QP of 1e-3 of the plan's scale.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.bench.cost import run_cost
from flatmpc.controllers.mpc_df import iterated
from flatmpc.experiment import Experiment

NATURAL = Path(__file__).parent / "natural_models"
TOL, FLOOR = 1e-3, 1e-6


def _samples(seed: int, miss: float) -> tuple[np.ndarray, ...]:
    """Samples X along V_old, their Jacobian W3, and the samples along V_new = V_old + dV: the linear prediction
    plus ``miss`` times the move, so that each state's miss over its move is about ``miss``."""
    rng = np.random.default_rng(seed)
    Np, nx, NU = 10, 3, 10
    X = rng.normal(size=(Np, nx))
    W3 = rng.normal(size=(Np, nx, NU))
    V_old = rng.normal(size=NU)
    dV = 0.1 * rng.normal(size=NU)
    lin = np.matmul(W3, dV)
    X_new = X + lin + miss * lin
    return X, W3, X_new, V_old, V_old + dV


def test_an_exact_linearization_settles_at_once() -> None:
    X, W3, X_new, V_old, V_new = _samples(0, 0.0)
    assert iterated._next_settles(X, W3, X_new, V_old, V_new, TOL, FLOOR)


@pytest.mark.parametrize("seed", range(5))
def test_the_estimate_is_the_contraction_times_the_move(seed: int) -> None:
    """The plan moved by ~0.1 of its scale: a contraction of 1e-4 settles (1e-5 estimated), one of 0.1 does not."""
    X, W3, X_new, V_old, V_new = _samples(seed, 1e-4)
    moved = np.max(np.abs(V_new - V_old)) / (np.max(np.abs(V_new)) + FLOOR)
    assert 0.01 < moved < 1.0
    assert iterated._next_settles(X, W3, X_new, V_old, V_new, TOL, FLOOR)
    X, W3, X_new, V_old, V_new = _samples(seed, 0.1)
    assert not iterated._next_settles(X, W3, X_new, V_old, V_new, TOL, FLOOR)
    # the same contraction with a tolerance above its estimate settles
    assert iterated._next_settles(X, W3, X_new, V_old, V_new, 0.1 * 1.5, FLOOR)


def test_a_state_whose_samples_did_not_move_gives_no_estimate() -> None:
    """Its linearization predicted a move the samples did not make: the miss is all there is, no ratio."""
    X, W3, X_new, V_old, V_new = _samples(1, 0.0)
    X_new[:, 1] = X[:, 1]
    assert not iterated._next_settles(X, W3, X_new, V_old, V_new, TOL, FLOOR)


def test_a_nonfinite_miss_does_not_settle() -> None:
    X, W3, X_new, V_old, V_new = _samples(2, 0.0)
    X_new[3, 0] = np.nan
    assert not iterated._next_settles(X, W3, X_new, V_old, V_new, TOL, FLOOR)


def test_the_maglevs_converged_steps_solve_one_qp() -> None:
    """Coil start at Np = 10 (the Python step): about one QP per step once the plans continue (2.16 before the early
    stop), and the closed-loop cost within 0.2 % of the iterations without it (measured 0.09 % lower)."""
    exp = Experiment.from_model(str(NATURAL / "maglev.py"), scenario="coil_start")
    exp = replace(exp, scenario=replace(exp.scenario, Np=10))
    c = exp.make_controller("mpc-df", engine="python")
    assert c._plan_sample is not None
    r = exp.run(c)
    assert c.n_qp <= 1.1 * r.n_steps, (c.n_qp, r.n_steps)
    J = run_cost(exp, r)
    stopped: list[bool] = []
    orig = iterated._next_settles

    def never(*args: object) -> bool:
        stopped.append(bool(orig(*args)))  # type: ignore[arg-type]
        return False

    iterated._next_settles = never
    try:
        c0 = exp.make_controller("mpc-df", engine="python")
        J0 = run_cost(exp, exp.run(c0))
    finally:
        iterated._next_settles = orig
    assert c0.n_qp >= 2 * r.n_steps and sum(stopped) > 0.9 * r.n_steps
    assert abs(J / J0 - 1.0) < 2e-3, (J, J0)

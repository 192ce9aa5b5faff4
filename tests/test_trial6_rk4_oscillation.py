"""The simulator's RK4 warning on a lightly damped oscillation names the complex h lambda that grows.

An elastic hoist cable (a 300 rad/s axial mode, damping ratio 1e-3) sampled at Ts = 40 ms with 4 RK4
substeps: h lambda = -0.003+3j, beyond RK4's imaginary-axis bound (about 2.83), so the mode grows. The
warning printed only the real part (``h lambda = -0.003``) beside "RK4 keeps a decaying mode decaying
for h lambda down to -2.79", which reads as stable. It also names the mode that grows most, which is not
always the one of largest magnitude.
"""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel
from flatmpc.stiffness import StiffMode, box_points, rk4_growth, stiff_mode


def _cable(w_n: float = 300.0) -> FlatSystem:
    z, vz, F = ca.SX.sym("z"), ca.SX.sym("vz"), ca.SX.sym("F")
    m, k, c = ca.SX.sym("m"), ca.SX.sym("k"), ca.SX.sym("c")
    return FlatSystem(
        name="t6_cable",
        states=[Signal(z, "m", "stretch", (-0.01, 0.01)), Signal(vz, "m/s", "stretch rate", (-1.0, 1.0))],
        inputs=[Signal(F, "N", "force", (-1e4, 1e4))],
        parameters=[Parameter(m, 2000.0, "kg"), Parameter(k, 2000.0 * w_n**2, "N/m"),
                    Parameter(c, 2 * 1e-3 * w_n * 2000.0, "N s/m")],
        dynamics=[vz, (F - k * z - c * vz) / m],
        flat_output=[z],
        output_names=["stretch"],
    )


def _experiment(substeps: int) -> Experiment:
    s = _cable()
    sc = Scenario(cost=CostWeights(Q={"z": 1.0, "vz": 1.0}, R=1.0), Ts=0.04, Np=5, duration=0.08,
                  x0={"z": 0.0, "vz": 0.0})
    return Experiment.from_model(LoadedModel(s.name, Path(__file__), s, sc, sys.modules[__name__]), substeps=substeps)


def test_the_warning_gives_the_complex_h_lambda_of_an_oscillation() -> None:
    res = _experiment(4).run("passive")
    ev = [e for e in res.events if e.kind == "unstable_integrator"]
    assert len(ev) == 1
    msg = ev[0].message
    assert "h lambda = -0.003+3j" in msg and "|h Im lambda|" in msg and "2.83" in msg
    assert "down to -2.79" not in msg
    assert "--substeps 8" in msg
    assert not [e for e in _experiment(8).run("passive").events if e.kind == "unstable_integrator"]


def test_fastest_growing_is_not_always_the_largest() -> None:
    h = 0.01
    damped = complex(-250.0, 100.0)    # |h lambda| = 2.69, heavily damped: decays under RK4
    ringing = complex(-0.3, 290.0)      # smaller magnitude (2.90 h), lightly damped: grows
    assert rk4_growth(h * damped) < 1.0 < rk4_growth(h * ringing)
    at = np.array([[1.0, 2.0], [3.0, 4.0]])
    mode = StiffMode(np.array([damped, ringing]), damped, at[0], at)
    lam, where = mode.fastest_growing(h)
    assert lam == ringing and np.array_equal(where, at[1])


def test_stiff_mode_keeps_where_each_eigenvalue_was_found() -> None:
    s = _cable()
    pts = box_points(s)
    mode = stiff_mode(s, pts, np.zeros(1), np.zeros(0), s.p_default)
    assert mode.where is not None and mode.where.shape == (mode.eigenvalues.size, 2)
    assert mode.largest == pytest.approx(complex(-0.3, 300.0), rel=1e-6) or \
        mode.largest == pytest.approx(complex(-0.3, -300.0), rel=1e-6)

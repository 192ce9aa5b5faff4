"""Fault injection, the inner loop at a singular decoupling: under ``input_hold="inner_loop"`` the
plant evaluates the input map continuously; where the decoupling matrix vanishes it holds the
controller's own (guarded) input instead of applying an infinite one, logs a ``singular`` event, and
a divergence that is the input map's fault says so instead of blaming the gains or poles.

Own test system (from ``tests/test_singular_decoupling.py``): input gain x1, singular at x1 = 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_singular_decoupling import _HeldV, singular_system

from flatmpc.controllers.registry import make_controller
from flatmpc.flatness import derive_flatness
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.simulation import SimulationOptions, simulate


@pytest.mark.parametrize("integrator", ["rk4", "cvodes"])
def test_inner_loop_from_the_singular_point_holds_the_controllers_input(integrator: str) -> None:
    system = singular_system("linear", x1_range=(-1.0, 1.0))
    maps = derive_flatness(system)
    opts = SimulationOptions(input_hold="inner_loop", maps=maps, integrator=integrator)
    res = simulate(system, _HeldV(1.0, u=0.5), None, 0.1, 0.02, x0={"x1": 0.0}, options=opts)
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
    assert res.u[0, 0] == 0.5  # the controller's u at the singular sample, not -inf
    singular = [e for e in res.events if e.kind == "singular"]
    assert singular and singular[0].step == 0 and "holds the controller's u = [0.5]" in singular[0].message


@pytest.mark.parametrize("name", ["mpc-df", "dfff"])
def test_flat_controllers_under_the_inner_loop_at_the_singular_point(name: str) -> None:
    system = singular_system("cos")
    maps = derive_flatness(system)
    sc = Scenario(cost=CostWeights(Q={"x1": 10.0, "x2": 1.0}, R=0.1), Ts=0.02, duration=0.2, Np=10,
                  x0={"x1": math.pi / 2, "x2": 0.0}, dfff_bandwidth=5.0, input_hold="inner_loop")
    ctrl = make_controller(name, system, maps, sc)
    opts = SimulationOptions(input_hold="inner_loop", maps=maps, input_limits=((-3.0,), (3.0,)))
    res = simulate(system, ctrl, None, sc.duration, sc.Ts, x0=sc.x0, options=opts)
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 3.0 + 1e-9)
    assert any(e.kind == "singular" for e in res.events)

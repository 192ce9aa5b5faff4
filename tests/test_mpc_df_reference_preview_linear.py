"""A linear state map that carries the disturbance (x = S z + Dr dbar), a reference and the preview model.

A van of our own following a leader: z = (gap, v_lead - vel), so vel = v_lead - z2 holds the leader's speed
through Dr. The prediction's states and x_ref = from_flat(z_ref, dbar_i) see the same previewed dbar_i, so Dr
cancels from the cost's error (``problem.cost_disturbance_map``); kept on the prediction's side only, it pulled
the speed toward the flat reference alone (vel_ref = 0) and the van, started at rest on its 30 m setpoint
behind a 25 m/s leader, braked at its torque limit for 1.5 s (the gap opened to 35.4 m, measured; J 53768
against NMPC's 7839 on the whole scenario).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from references_systems import ConstantDisturbance

from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.flatness import derive_flatness
from flatmpc.references import Setpoint
from flatmpc.simulation import simulate
from flatmpc.system import FlatSystem, Parameter, Signal

V_LEAD, GAP = 25.0, 30.0


def _van() -> FlatSystem:
    gap, vel, T, vl = (ca.SX.sym(n) for n in ("gap", "vel", "T", "v_lead"))
    m, k, rw, cd = (ca.SX.sym(n) for n in ("m", "ig_over_rw", "rw", "drag"))
    return FlatSystem(
        name="gap_follower",
        states=[Signal(gap, "m", "gap to the leader", (0.0, 120.0)), Signal(vel, "m/s", "own speed", (0.0, 40.0))],
        inputs=[Signal(T, "N m", "motor torque", (-600.0, 600.0))],
        disturbances=[Signal(vl, "m/s", "leader speed", (0.0, 40.0))],
        parameters=[Parameter(m, 3500.0, "kg"), Parameter(k, 25.7, "1/m"), Parameter(rw, 0.35, "m"),
                    Parameter(cd, 0.72, "kg/m")],
        dynamics=[vl - vel, (k * T - cd * vel**2) / m],
        flat_output=[gap],
        output_names=["distance"],
    )


@pytest.fixture(scope="module")
def van():
    system = _van()
    return system, derive_flatness(system)


@pytest.mark.parametrize("engine", ["python", pytest.param("c", marks=[pytest.mark.slow, pytest.mark.compiled])])
@pytest.mark.parametrize("limits", [False, True], ids=["box", "rows"])
def test_the_van_holds_its_setpoint_behind_a_steady_leader(van, engine, limits):
    system, maps = van
    assert maps.state_map_kind == "linear"
    # with rows: the u-held prediction re-discretized along the plan (the C step with rows runs that one)
    kw = {"u_min": [-300.0], "u_max": [150.0], "prediction_hold": "u", "hold_update_tol": 0.05} if limits else {}
    c = MPCDFController(system, maps, MPCDFOptions(
        Ts=0.1, Np=30, Q={"gap": 1.0, "vel": 1.0}, R=1e-2, reference=Setpoint({"distance": GAP}),
        disturbance_model="preview", engine=engine, **kw))
    r = simulate(system, c, ConstantDisturbance(V_LEAD), 3.0, 0.1, x0=np.array([GAP, V_LEAD]))
    u_eq = 0.72 * V_LEAD**2 / 25.7  # the torque that holds the speed against the drag
    assert np.max(np.abs(r.x[:, 0] - GAP)) <= 1e-6, r.x[:, 0]
    np.testing.assert_allclose(r.u[:, 0], u_eq, rtol=1e-6)

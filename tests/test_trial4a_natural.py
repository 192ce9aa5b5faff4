"""Systems a new control engineer writes in physical coordinates, far from zero (each a model file of its own).

* A planar two-link arm with gravity, angles from the downward vertical, viscous joint friction, written with
  its mass matrix and ``casadi.solve``; held at shoulder 60 deg, elbow 90 deg and stepped to (100, 40) deg
  with both torque limits binding. MPC-DF (every stage's torque rows, u-held prediction) must reach
  NMPC-IPOPT's closed-loop cost of the same problem within 1 % and never apply a torque beyond a limit.
* A satellite's pitch axis with a reaction wheel and the gravity-gradient torque, written as a two-inertia
  system ``M [w', Om']' = [T_gg, tau]'``: the total angular momentum h is a flat output of relative degree 3
  only because tau cancels algebraically in h' (CasADi does not simplify it away in this form). The chain
  must name that cancellation and the maps must verify.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

import flatmpc
from flatmpc.compare import compare

ARM = textwrap.dedent('''
    import math
    import casadi as ca
    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.references import Setpoint

    DEG = math.pi / 180

    def build():
        q1, q2, w1, w2 = (ca.SX.sym(n) for n in ("q1", "q2", "w1", "w2"))
        tau1, tau2 = ca.SX.sym("tau1"), ca.SX.sym("tau2")
        m1, m2, l1, lc1, lc2, I1, I2, b1, b2, g = (
            ca.SX.sym(n) for n in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "b1", "b2", "g"))
        c2 = ca.cos(q2)
        M = ca.vertcat(
            ca.horzcat(I1 + I2 + m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2),
                       I2 + m2 * (lc2**2 + l1 * lc2 * c2)),
            ca.horzcat(I2 + m2 * (lc2**2 + l1 * lc2 * c2), I2 + m2 * lc2**2))
        h = m2 * l1 * lc2 * ca.sin(q2)
        C = ca.vertcat(-h * (2 * w1 * w2 + w2**2), h * w1**2)
        G = ca.vertcat((m1 * lc1 + m2 * l1) * g * ca.sin(q1) + m2 * lc2 * g * ca.sin(q1 + q2),
                       m2 * lc2 * g * ca.sin(q1 + q2))
        qdd = ca.solve(M, ca.vertcat(tau1, tau2) - C - ca.vertcat(b1 * w1, b2 * w2) - G)
        return FlatSystem(
            name="trial_arm",
            states=[Signal(q1, "rad", "shoulder from the downward vertical", (-30 * DEG, 150 * DEG)),
                    Signal(q2, "rad", "elbow relative to link 1", (0.0, 150 * DEG)),
                    Signal(w1, "rad/s", "shoulder rate", (-4.0, 4.0)),
                    Signal(w2, "rad/s", "elbow rate", (-4.0, 4.0))],
            inputs=[Signal(tau1, "N m", "shoulder torque", (-60.0, 60.0), limits=(-30.0, 30.0)),
                    Signal(tau2, "N m", "elbow torque", (-20.0, 20.0), limits=(-8.0, 8.0))],
            parameters=[Parameter(m1, 4.0, "kg"), Parameter(m2, 2.5, "kg"), Parameter(l1, 0.4, "m"),
                        Parameter(lc1, 0.2, "m"), Parameter(lc2, 0.18, "m"),
                        Parameter(I1, 4.0 * 0.4**2 / 12, "kg m^2"), Parameter(I2, 2.5 * 0.3**2 / 12, "kg m^2"),
                        Parameter(b1, 0.5, "N m s/rad"), Parameter(b2, 0.3, "N m s/rad"),
                        Parameter(g, 9.81, "m/s^2")],
            dynamics=[w1, w2, qdd[0], qdd[1]],
            flat_output=[q1, q2],
            output_names=["shoulder", "elbow"],
        )

    def scenario():
        return Scenario(
            cost=CostWeights(Q={"q1": 1 / (2 * DEG) ** 2, "q2": 1 / (2 * DEG) ** 2,
                                "w1": 1 / 0.5**2, "w2": 1 / 0.5**2}, R=1.0 / 40.0**2),
            v_bounds=(-40.0, 40.0), Ts=0.01, Np=10, duration=0.5,
            x0={"q1": 60 * DEG, "q2": 90 * DEG},
            reference=Setpoint({"shoulder": [(0.0, 60 * DEG), (0.05, 100 * DEG)],
                                "elbow": [(0.0, 90 * DEG), (0.05, 40 * DEG)]}),
        )
''')

SATELLITE = textwrap.dedent('''
    import casadi as ca
    from flatmpc import FlatSystem, Parameter, Signal

    def build():
        th, w, Om, tau = (ca.SX.sym(n) for n in ("theta", "w", "Om", "tau"))
        J, Jw, n, dI = (ca.SX.sym(s) for s in ("J", "Jw", "n", "dI"))
        Tgg = -1.5 * n**2 * dI * ca.sin(2 * th)
        M = ca.vertcat(ca.horzcat(J + Jw, Jw), ca.horzcat(Jw, Jw))
        acc = ca.solve(M, ca.vertcat(Tgg, tau))
        return FlatSystem(
            name="sat_pitch",
            states=[Signal(th, "rad", "pitch from nadir", (-0.6, 0.6)),
                    Signal(w, "rad/s", "body pitch rate", (-0.02, 0.02)),
                    Signal(Om, "rad/s", "wheel speed relative to the body", (-700.0, 700.0))],
            inputs=[Signal(tau, "N m", "wheel motor torque", (-0.05, 0.05))],
            parameters=[Parameter(J, 12.0, "kg m^2"), Parameter(Jw, 3.2e-3, "kg m^2"),
                        Parameter(n, 1.1e-3, "rad/s"), Parameter(dI, 4.0, "kg m^2")],
            dynamics=[w, acc[0], acc[1]],
            flat_output=[J * w + Jw * (w + Om)],
            output_names=["h"],
        )
''')


def _model_file(folder: Path, name: str, source: str) -> Path:
    path = folder / f"{name}.py"
    path.write_text(source)
    return path


@pytest.fixture(scope="module")
def arm_runs(tmp_path_factory):
    path = _model_file(tmp_path_factory.mktemp("trial4a"), "trial_arm", ARM)
    cmp = compare(str(path), ["mpc-df", "nmpc-ipopt"])
    return {r.name: r for r in cmp.runs}


@pytest.mark.slow
def test_arm_far_from_zero_mpc_df_reaches_nmpc_cost_with_binding_torques(arm_runs) -> None:
    mpc, nmpc = arm_runs["mpc-df"], arm_runs["nmpc-ipopt"]
    assert abs(mpc.cost - nmpc.cost) <= 0.01 * nmpc.cost, (mpc.cost, nmpc.cost)
    u = np.asarray(mpc.result.u)
    assert np.max(u[:, 0]) >= 29.9  # the shoulder torque limit binds during the move
    assert np.all(u[:, 0] <= 30.0 + 1e-9) and np.all(u[:, 0] >= -30.0 - 1e-9)
    assert np.all(np.abs(u[:, 1]) <= 8.0 + 1e-9)
    q_end = np.degrees(np.asarray(mpc.result.x)[-1, :2])
    assert np.allclose(q_end, [100.0, 40.0], atol=0.5), q_end


def test_satellite_momentum_output_cancels_the_wheel_torque_algebraically(tmp_path) -> None:
    model = flatmpc.load_model(str(_model_file(tmp_path, "sat_pitch", SATELLITE)))
    maps = flatmpc.derive_flatness(model.system)
    assert tuple(maps.relative_degrees) == (3,)
    assert ("h", 1, ("tau",)) in tuple(maps.cancellations)
    assert maps.verification.passed, maps.verification.message
    # the state map inverts h' = T_gg for the attitude: 5 deg off nadir, at rest, wheel at 300 rad/s
    x = np.array([math.radians(5.0), 0.0, 300.0])
    z = np.asarray(maps.to_flat(x, np.zeros(0), np.array([12.0, 3.2e-3, 1.1e-3, 4.0]))).ravel()
    x_back = maps.evaluate_state(z, np.zeros(0))
    assert np.allclose(np.ravel(x_back), x, rtol=1e-9, atol=1e-12)

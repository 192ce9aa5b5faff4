"""Three systems a control engineer writes in physical units: a boost converter, a PMSM, a car.

* boost converter (averaged): inductor current i [A], output voltage v [V], duty cycle d in
  [0, 0.9]; the output voltage is non-minimum-phase, the flat output is the stored energy
  E = L i^2/2 + C v^2/2 (its first derivative loses d only algebraically); 12 V -> 24 V into 24 ohm;
* PMSM in dq coordinates: i_d, i_q [A], speed w [rad/s], inputs v_d, v_q [V] with +-150 V limits
  that bind accelerating to 3000 rpm; flat outputs i_d and w;
* car, longitudinal: speed v [m/s], traction force F [N] with a 0.3 s lag, F_cmd in
  [-9000, 3500] N (binds from rest), drag c v^2 and rolling resistance with tanh(v / eps).

Each closed loop is checked against physics (the equilibrium it must settle at, the limits it
must hold) and MPC-DF's closed-loop cost against NMPC-IPOPT's on the same scenario.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.bench.cost import run_cost
from flatmpc.experiment import Experiment
from flatmpc.flatness import derive_flatness
from flatmpc.model_loader import LoadedModel
from flatmpc.references import Setpoint

L_B, C_B, R_B, VIN = 220e-6, 470e-6, 24.0, 12.0
W_RATED = 3000 * 2 * math.pi / 60


def boost_system() -> FlatSystem:
    i, v, d = (ca.SX.sym(n) for n in ("i", "v", "d"))
    L, C, R, Vin = (ca.SX.sym(n) for n in ("L", "C", "R", "Vin"))
    return FlatSystem(
        name="boost",
        states=[Signal(i, "A", "inductor current", (0.2, 8.0)), Signal(v, "V", "output voltage", (8.0, 40.0))],
        inputs=[Signal(d, "1", "duty cycle", (0.0, 0.9), limits=(0.0, 0.9))],
        parameters=[Parameter(L, L_B, "H"), Parameter(C, C_B, "F"), Parameter(R, R_B, "ohm"),
                    Parameter(Vin, VIN, "V")],
        dynamics=[(Vin - (1 - d) * v) / L, ((1 - d) * i - v / R) / C],
        flat_output=[L * i**2 / 2 + C * v**2 / 2],
        output_names=["energy"],
    )


def boost_scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"i": 1.0, "v": 1.0}, R=1e-12), Ts=50e-6, Np=20, duration=0.02,
        x0={"i": 0.5, "v": 12.0}, limits={"d": (0.0, 0.9)},
        reference=Setpoint({"energy": L_B * 2.0**2 / 2 + C_B * 24.0**2 / 2}),
    )


def pmsm_system() -> FlatSystem:
    i_d, i_q, w, v_d, v_q, TL = (ca.SX.sym(n) for n in ("i_d", "i_q", "w", "v_d", "v_q", "T_L"))
    Rs, Ld, Lq, psi, p, J, B = (ca.SX.sym(n) for n in ("Rs", "Ld", "Lq", "psi", "p", "J", "B"))
    torque = 1.5 * p * (psi * i_q + (Ld - Lq) * i_d * i_q)
    return FlatSystem(
        name="pmsm",
        states=[Signal(i_d, "A", "d-axis current", (-15.0, 5.0)), Signal(i_q, "A", "q-axis current", (-25.0, 25.0)),
                Signal(w, "rad/s", "mechanical speed", (-50.0, 400.0))],
        inputs=[Signal(v_d, "V", "d-axis voltage", (-150.0, 150.0), limits=(-150.0, 150.0)),
                Signal(v_q, "V", "q-axis voltage", (-150.0, 150.0), limits=(-150.0, 150.0))],
        disturbances=[Signal(TL, "N m", "load torque", (-2.0, 2.0))],
        parameters=[Parameter(Rs, 0.5, "ohm"), Parameter(Ld, 4e-3, "H"), Parameter(Lq, 6e-3, "H"),
                    Parameter(psi, 0.1, "Wb"), Parameter(p, 4.0, "1"), Parameter(J, 1e-3, "kg m^2"),
                    Parameter(B, 1e-4, "N m s")],
        dynamics=[(v_d - Rs * i_d + p * w * Lq * i_q) / Ld,
                  (v_q - Rs * i_q - p * w * (Ld * i_d + psi)) / Lq,
                  (torque - B * w - TL) / J],
        flat_output=[i_d, w],
        output_names=["current_d", "speed"],
    )


def pmsm_scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"i_d": 1.0, "i_q": 0.1, "w": 1.0}, R=[1e-10, 1e-14]), Ts=1e-4, Np=20, duration=0.03,
        limits={"v_d": (-150.0, 150.0), "v_q": (-150.0, 150.0), "i_q": (-20.0, 20.0), "i_d": (-12.0, 3.0)},
        reference=Setpoint({"current_d": 0.0, "speed": W_RATED}),
    )


def car_system() -> FlatSystem:
    v, F, Fc, th = (ca.SX.sym(n) for n in ("v", "F", "F_cmd", "theta"))
    m, g, rho, cdA, cr, eps, tau = (ca.SX.sym(n) for n in ("m", "g", "rho", "cdA", "cr", "eps", "tau"))
    resist = 0.5 * rho * cdA * v**2 + m * g * cr * ca.tanh(v / eps) + m * g * ca.sin(th)
    return FlatSystem(
        name="car",
        states=[Signal(v, "m/s", "speed", (-2.0, 45.0)), Signal(F, "N", "traction force", (-10000.0, 5000.0))],
        inputs=[Signal(Fc, "N", "commanded force", (-10000.0, 5000.0), limits=(-9000.0, 3500.0))],
        disturbances=[Signal(th, "rad", "road grade", (-0.1, 0.1))],
        parameters=[Parameter(m, 1500.0, "kg"), Parameter(g, 9.81, "m/s^2"), Parameter(rho, 1.2, "kg/m^3"),
                    Parameter(cdA, 0.7, "m^2"), Parameter(cr, 0.012, "1"), Parameter(eps, 0.05, "m/s"),
                    Parameter(tau, 0.3, "s")],
        dynamics=[(F - resist) / m, (Fc - F) / tau],
        flat_output=[v],
        output_names=["speed"],
    )


def car_scenario() -> Scenario:
    return Scenario(
        cost=CostWeights(Q={"v": 1.0, "F": 1e-8}, R=1e-2), Ts=0.05, Np=20, duration=18.0,
        x0={"v": 0.0, "F": 0.0}, limits={"F_cmd": (-9000.0, 3500.0)}, reference=Setpoint({"speed": 25.0}),
    )


def _experiment(system: FlatSystem, scenario: Scenario) -> Experiment:
    model = LoadedModel(system.name, Path(__file__), system, scenario, sys.modules[__name__])
    return Experiment.from_model(model)


def _cost(exp: Experiment, result) -> float:
    """The closed-loop cost J as flatmpc compare and bench report it."""
    return run_cost(exp, result)


def test_boost_energy_output_is_flat_through_an_algebraic_cancellation():
    maps = derive_flatness(boost_system())
    assert tuple(maps.relative_degrees) == (2,)
    assert maps.verification.passed, maps.verification.message
    assert maps.cancellations, "E' = Vin i - v^2/R loses d only algebraically: the summary should list it"


@pytest.mark.slow
def test_boost_mpc_df_settles_at_24_volt_with_the_duty_cycle_in_its_box():
    exp = _experiment(boost_system(), boost_scenario())
    res = exp.run("mpc-df")
    i_end, v_end = res.x[-1]
    # the averaged converter's equilibrium at 24 V into 24 ohm from 12 V: i = v^2 / (R Vin) = 2 A, d = 1 - Vin / v
    assert abs(v_end - 24.0) < 1e-4 and abs(i_end - 2.0) < 1e-4
    assert abs(res.u[-1, 0] - 0.5) < 1e-4
    assert res.u.min() >= 0.0 and res.u.max() <= 0.9 + 1e-12
    assert res.u.max() == pytest.approx(0.9)  # the limit binds on the way up
    assert res.x[:, 1].min() < 12.0  # the non-minimum-phase dip of the output voltage


@pytest.mark.slow
def test_pmsm_mpc_df_reaches_3000_rpm_under_binding_voltage_limits_at_nmpc_cost():
    exp = _experiment(pmsm_system(), pmsm_scenario())
    df, nm = exp.run("mpc-df"), exp.run("nmpc-ipopt")
    for res in (df, nm):
        assert abs(res.x[-1, 2] - W_RATED) < 1e-3 and abs(res.x[-1, 0]) < 1e-3
        assert np.abs(res.u).max() <= 150.0 + 1e-9
    assert np.abs(df.u).max() == pytest.approx(150.0)  # the voltage limit binds
    assert _cost(exp, df) == pytest.approx(_cost(exp, nm), rel=0.01)


@pytest.mark.slow
def test_car_mpc_df_from_rest_with_the_engine_limit_binding_at_nmpc_cost():
    exp = _experiment(car_system(), car_scenario())
    df, nm = exp.run("mpc-df"), exp.run("nmpc-ipopt")
    for res in (df, nm):
        assert abs(res.x[-1, 0] - 25.0) < 1e-4
        assert res.u.max() <= 3500.0 + 1e-9
    assert df.u.max() == pytest.approx(3500.0)
    # at 25 m/s on the level: F = drag + rolling resistance = 0.5 rho cdA v^2 + m g cr
    assert df.x[-1, 1] == pytest.approx(0.5 * 1.2 * 0.7 * 25.0**2 + 1500.0 * 9.81 * 0.012, rel=1e-4)
    assert _cost(exp, df) == pytest.approx(_cost(exp, nm), rel=0.01)


def test_boost_rootfinder_state_map_is_refused_by_the_c_step_with_rows():
    from flatmpc.controllers.mpc_df.c_engine_nonlinear import nonlinear_engine_unsupported

    exp = _experiment(boost_system(), boost_scenario())
    c = exp.make_controller("mpc-df", engine="python")
    why = nonlinear_engine_unsupported(c)
    assert why is not None and "closed-form" in why


def test_a_rootfinder_is_refused_before_any_compiler_runs(capsys):
    # CasADi writes '#error' for a Newton rootfinder and warns on stderr: the generated source is refused with
    # the rootfinder named, nothing of CasADi's reaches the user, and no build is attempted
    import casadi as ca

    from flatmpc.compiled.binding import generate_source

    x, z = ca.SX.sym("x"), ca.SX.sym("z")
    rf = ca.rootfinder("cubic_inverse", "newton", ca.Function("g", [x, z], [x**3 + x - z]))
    f = ca.Function("f", [z], [rf(ca.SX(0.5), z)])
    with pytest.raises(RuntimeError, match=r"cubic_inverse \(a Newton rootfinder\)"):
        generate_source(f)
    assert "CasADi" not in capsys.readouterr().err
    ok = ca.Function("g2", [z], [z**3])
    assert "#error" not in generate_source(ok)

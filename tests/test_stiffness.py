"""RK4's stability on a stiff plant (flatmpc.stiffness): the substeps the controller's samples take, and the
simulator's warning when its own substeps let a decaying mode grow. A slider on a spring with Stribeck/tanh
friction, started at rest where the friction is steepest (lambda = -7510 1/s at Ts = 2 ms)."""

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
from flatmpc.controllers.mpc_df.plan_sample import SAMPLE_TOL
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel
from flatmpc.references import Setpoint
from flatmpc.simulation import SimulationOptions
from flatmpc.stiffness import (
    StiffMode,
    accurate_substeps,
    box_mode,
    box_points,
    rk4_growth,
    rk4_sample_error,
    stable_substeps,
    stiff_mode,
)


def _slider() -> FlatSystem:
    x, v, F = ca.SX.sym("x"), ca.SX.sym("v"), ca.SX.sym("F")
    m, k1, k3, Fc, Fs, vs, eps, b = (ca.SX.sym(n) for n in ("m", "k1", "k3", "Fc", "Fs", "vs", "eps", "b"))
    Ff = (Fc + (Fs - Fc) * ca.exp(-(v / vs) ** 2)) * ca.tanh(v / eps) + b * v
    return FlatSystem(
        name="stribeck_slider",
        states=[Signal(x, "m", "position", (-0.01, 0.06)), Signal(v, "m/s", "velocity", (-0.5, 0.5))],
        inputs=[Signal(F, "N", "force", (-500.0, 500.0), limits=(-50.0, 320.0))],
        parameters=[Parameter(m, 2.0, "kg"), Parameter(k1, 2000.0, "N/m"), Parameter(k3, 5.0e6, "N/m^3"),
                    Parameter(Fc, 10.0, "N"), Parameter(Fs, 15.0, "N"), Parameter(vs, 0.01, "m/s"),
                    Parameter(eps, 1.0e-3, "m/s"), Parameter(b, 20.0, "N s/m")],
        dynamics=[v, (F - k1 * x - k3 * x**3 - Ff) / m],
        flat_output=[x],
        output_names=["pos"],
    )


def _experiment(duration: float = 0.3, substeps: int = 4) -> Experiment:
    sc = Scenario(cost=CostWeights(Q={"x": 1 / 0.0005**2, "v": 1 / 0.05**2}, R=1 / 50.0**2), Ts=0.002, Np=20,
                  duration=duration, x0={"x": 0.020, "v": 0.0}, limits={"F": (-50.0, 320.0)},
                  reference=Setpoint({"pos": [(0.0, 0.020), (0.05, 0.035)]}))
    s = _slider()
    return Experiment.from_model(LoadedModel(s.name, Path(__file__), s, sc, sys.modules[__name__]), substeps=substeps)


def test_rk4_growth_factor():
    assert rk4_growth(0.0) == pytest.approx(1.0)
    assert rk4_growth(-2.785293563405282) == pytest.approx(1.0, abs=1e-9)  # the real-axis bound
    assert rk4_growth(-3.75) == pytest.approx(3.73, abs=0.01)
    assert rk4_growth(-1.0) < 1.0


def test_stiff_mode_and_substeps_on_a_linear_system():
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    u = ca.SX.sym("u")
    s = FlatSystem(name="two_rates", states=[Signal(a, "1", "fast", (-1, 1)), Signal(b, "1", "slow", (-1, 1))],
                   inputs=[Signal(u, "1", "u", (-1, 1))], dynamics=[-7500.0 * a + b, -b + u], flat_output=[b])
    mode = stiff_mode(s, box_points(s), np.zeros(1), np.zeros(0), np.zeros(0))
    assert mode.largest == pytest.approx(-7500.0)
    assert stable_substeps(mode, 0.002, 4) == 8  # h lambda -3.75 at 4, -1.875 at 8
    assert stable_substeps(mode, 0.0002, 4) == 4  # -0.375: already stable


def test_the_slider_is_found_stiff_at_rest():
    s = _slider()
    mode = stiff_mode(s, box_points(s), np.array([135.0]), np.zeros(0), s.p_default)
    assert mode.largest.real == pytest.approx(-(15.0 / 1e-3 + 20.0) / 2.0, rel=1e-3)  # and the spring's
    assert mode.at[1] == 0.0  # at rest


@pytest.mark.compiled
@pytest.mark.slow  # its C step's compile and two closed loops: about 10 s
def test_mpc_df_samples_the_stiff_plant_stably_and_the_c_step_equals_python():
    exp = _experiment(substeps=8)  # the plant integrated stably: it does not amplify rounding itself
    c = exp.make_controller("mpc-df")
    py = exp.make_controller("mpc-df", engine="python")
    assert c._engine is not None  # the C step with rows
    assert c._sample_substeps() == 8 and py._sample_substeps() == 8
    rc, rp = exp.run(c), exp.run(py)
    scale = max(1.0, float(np.max(np.abs(rp.u))))
    # at 4 substeps the sample multiplied rounding by ~200 per step: u apart by 2 % of its range after 130 steps
    assert float(np.max(np.abs(rc.u - rp.u))) <= 1e-9 * scale


def test_quarter_car_samples_take_the_substeps_its_wheel_hop_needs():
    exp = Experiment.from_model("quarter_car", scenario="highway_bump")
    c = exp.make_controller("mpc-df")
    mode = box_mode(exp.system, c.p, [c.ocp.x_lin])
    # the wheel hop at lambda Ts = 0.42: 1 substep errs by 1.2e-4, 2 by 6.9e-6 (<= SAMPLE_TOL), 4 by 4.2e-7
    assert c._sample_substeps() == 2
    assert rk4_sample_error(mode.modes, 0.005, 2) <= SAMPLE_TOL < rk4_sample_error(mode.modes, 0.005, 1)


def test_accurate_substeps_counts_growing_modes_and_keeps_the_stable_cap():
    slow = StiffMode(np.array([-1.0 + 0j]), -1.0 + 0j, np.zeros(1), modes=np.array([-1.0 + 0j]))
    assert accurate_substeps(slow, 0.01, 1e-5, 4) == 1  # lambda Ts = 0.01: 8e-13 at one step
    # an unstable mode (a levitated ball's +60 1/s) is not among the decaying eigenvalues but sets the error
    unstable = StiffMode(np.array([-1.0 + 0j]), -1.0 + 0j, np.zeros(1), modes=np.array([-1.0 + 0j, 60.0 + 0j]))
    n = accurate_substeps(unstable, 0.05, 1e-5, 64)
    assert rk4_sample_error(unstable.modes, 0.05, n) <= 1e-5 < rk4_sample_error(unstable.modes, 0.05, n // 2)
    assert n > 1
    # never above the cap (the stable count): a mode too fast for the tolerance there keeps the cap
    fast = StiffMode(np.array([-400.0 + 0j]), -400.0 + 0j, np.zeros(1), modes=np.array([-400.0 + 0j]))
    assert accurate_substeps(fast, 0.005, 1e-12, 4) == 4
    # and never where RK4 grows a decaying mode, however small the error elsewhere
    stiff = StiffMode(np.array([-7500.0 + 0j]), -7500.0 + 0j, np.zeros(1), modes=np.array([-7500.0 + 0j]))
    assert accurate_substeps(stiff, 0.002, 1.0, 8) == 8


def test_the_simulator_warns_of_its_unstable_rk4():
    res = _experiment(duration=0.02).run("passive")
    ev = [e for e in res.events if e.kind == "unstable_integrator"]
    assert len(ev) == 1 and ev[0].step == 0
    assert "--substeps 8" in ev[0].message and "-7510 1/s at x = 0, v = 0" in ev[0].message
    res8 = _experiment(duration=0.02, substeps=8).run("passive")
    assert not [e for e in res8.events if e.kind == "unstable_integrator"]
    cv = Experiment.from_model("quarter_car", road="paper", duration=0.05).run("passive")
    assert not [e for e in cv.events if e.kind == "unstable_integrator"]


def test_cvodes_is_not_checked():
    exp = _experiment(duration=0.02)
    opts = SimulationOptions(integrator="cvodes")
    from flatmpc.simulation.events import _integrator_events

    assert _integrator_events(exp.system, opts, 0.002, np.zeros(2), exp.system.p_default) == []


def test_nmpc_predicts_with_the_plants_substeps():
    exp = _experiment(duration=0.02, substeps=8)
    assert exp.make_controller("nmpc-ipopt").options.substeps == 8
    assert exp.make_controller("nmpc-ipopt", substeps=2).options.substeps == 2  # its own option stands
    assert _experiment(duration=0.02).make_controller("nmpc-sqp").options.substeps == 4

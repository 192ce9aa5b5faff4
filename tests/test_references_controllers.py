"""Every controller tracks a reference: setpoints on a system whose maps are singular at x = 0.

The system (``references_systems.build_cubic_valve``) is the tests' own: its operating points
have x != 0 and u != 0, its state map is nonlinear and singular at x = 0, so regulation to the
flat origin is impossible there and the reference must carry the operating point.
"""

from __future__ import annotations

import numpy as np
import pytest
from references_systems import ConstantDisturbance, build_cubic_valve

from flatmpc.controllers.baselines import LQRController, LQROptions
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.controllers.registry import make_controller
from flatmpc.errors import ConfigurationError, FlatMPCError
from flatmpc.flatness import derive_flatness
from flatmpc.references import Setpoint, plan_point_to_point
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.simulation import SimulationOptions, simulate

Y0, Y1, T_STEP = 1.0, 2.0, 1.0  # level setpoints [m] and the step time [s]
STEP = Setpoint({"y": [(0.0, Y0), (T_STEP, Y1)]})
TS, NP, DURATION = 0.05, 20, 4.0


@pytest.fixture(scope="module")
def cubic():
    system = build_cubic_valve()
    return system, derive_flatness(system)


def _scenario(reference=STEP) -> Scenario:
    return Scenario(cost=CostWeights(Q={"q": 1.0}, R=1e-2), Ts=TS, Np=NP, duration=DURATION, dfff_bandwidth=3.0,
                    reference=reference)


def _run(cubic, name: str, disturbance=None, **overrides):
    system, maps = cubic
    ctrl = make_controller(name, system, maps, _scenario(), **overrides)
    dbar0 = np.zeros(maps.n_dbar) if disturbance is None else np.array([disturbance.value, 0.0])
    x0 = STEP.bind(maps).x(0.0, dbar=dbar0)  # at rest on the first setpoint (s != 0, u != 0)
    assert abs(x0[0]) > 0.5 and np.all(np.isfinite(x0))
    return simulate(system, ctrl, disturbance, DURATION, TS, x0=x0), ctrl


def _settling_time(t: np.ndarray, y: np.ndarray, target: float, band: float, t0: float) -> float:
    """Time after t0 from which |y - target| <= band for good [s]."""
    out = (np.abs(y - target) > band) & (t >= t0)
    return float(t[out].max() - t0 + (t[1] - t[0])) if out.any() else 0.0


def test_mpc_df_at_a_singular_origin_says_to_give_a_reference(cubic):
    system, maps = cubic
    with pytest.raises(ConfigurationError, match=r"singular at the flat origin.*reference=Setpoint"):
        MPCDFController(system, maps, MPCDFOptions(Ts=TS, Np=NP, Q={"q": 1.0}, R=1e-2))
    # the same options with the operating point as the reference build (linearized there)
    ctrl = MPCDFController(system, maps, MPCDFOptions(Ts=TS, Np=NP, Q={"q": 1.0}, R=1e-2, reference=STEP))
    assert np.all(np.isfinite(ctrl.H)) and "previewed over the horizon" in ctrl.describe()


@pytest.mark.parametrize("disturbed", [False, True], ids=["w=0", "w=0.03"])
@pytest.mark.parametrize(
    ("name", "overrides"),
    [("mpc-df", {}), ("mpc-df-preview", {}), ("nmpc-ipopt", {}), ("nmpc-ipopt", {"decision": "u"}),
     ("nmpc-sqp", {"max_sqp_iter": 10}), ("dfff", {})],
    ids=["mpc-df", "mpc-df-preview", "nmpc-ipopt", "nmpc-ipopt-u", "nmpc-sqp", "dfff"],
)
def test_setpoint_step_is_tracked(cubic, name, overrides, disturbed):
    dist = ConstantDisturbance(0.03) if disturbed else None
    r, _ = _run(cubic, name, dist, **overrides)
    y = r.x[:, 1]
    assert np.all(r.status == 0)
    ts = _settling_time(r.t, y, Y1, 0.02 * (Y1 - Y0), T_STEP)
    assert ts < 1.0 + 1.0, f"{name}: settles within 2 % in {ts:.2f} s"
    assert abs(y[-1] - Y1) < 5e-3 * (Y1 - Y0)
    # held by a state and input far from the singular origin
    assert r.x[-1, 0] > 0.5 and r.u[-1, 0] > 1.0


def test_lqr_tracks_the_setpoint_on_the_error(cubic):
    r, ctrl = _run(cubic, "lqr")
    assert _settling_time(r.t, r.x[:, 1], Y1, 0.02 * (Y1 - Y0), T_STEP) < 2.0
    assert abs(r.x[-1, 1] - Y1) < 5e-3 * (Y1 - Y0)
    assert "u = u_ref - K (x - x_ref)" in ctrl.describe()
    system, _ = cubic
    with pytest.raises(ConfigurationError, match="needs the flatness maps"):
        LQRController(system, LQROptions(Ts=TS, Q={"q": 1.0}, reference=STEP))
    # at the origin the level is not reachable (s = 0 kills k s^3): a zero level gain there; the
    # reference's operating point gives the linearization that tracks
    at_origin = LQRController(system, LQROptions(Ts=TS, Q={"q": 1.0}))
    assert abs(at_origin.K[0, 1]) < 1e-12 < abs(ctrl.K[0, 1])


def test_mpc_previews_the_step_and_dfff_does_not(cubic):
    """MPC reads the reference over its horizon (it moves before the step); DF-FF reads it at t."""
    before = None
    for name in ("mpc-df", "nmpc-ipopt", "dfff"):
        r, _ = _run(cubic, name)
        pre = r.x[(r.t < T_STEP), 1]
        moved = float(np.max(np.abs(pre - Y0)))
        if name == "dfff":
            assert moved < 1e-9
        else:
            assert moved > 0.1 * (Y1 - Y0), f"{name} did not anticipate the step"
            # it starts moving no earlier than one horizon ahead of the step
            first = r.t[np.argmax(np.abs(r.x[:, 1] - Y0) > 1e-6)]
            assert T_STEP - NP * TS - TS <= first < T_STEP
            before = moved if before is None else before
    assert before is not None


def test_mpc_df_cost_close_to_nmpc_on_the_same_reference(cubic):
    system, maps = cubic
    bound = STEP.bind(maps)
    costs = {}
    for name in ("mpc-df", "nmpc-ipopt"):
        r, _ = _run(cubic, name)
        n = r.u.shape[0]
        _, v_ref = bound.flat(r.t[:n])
        x_ref = bound.x(r.t[:n])
        v = r.v if r.v is not None else np.array(
            [np.asarray(maps.flat_input(r.x[k], r.u[k], np.zeros(2), system.p_default)).ravel() for k in range(n)])
        costs[name] = float(np.sum((r.x[:n, 1] - x_ref[:, 1]) ** 2) + 1e-2 * np.sum((v[:, 0] - v_ref[:, 0]) ** 2))
    assert costs["mpc-df"] == pytest.approx(costs["nmpc-ipopt"], rel=0.05)


def test_zero_setpoint_is_regulation(loaded_model, derived_maps):
    """A zero setpoint gives the same run as no reference (quarter car, MPC-DF, DF-FF, LQR)."""
    qc = loaded_model("quarter_car")
    maps = derived_maps("quarter_car")
    from dataclasses import replace

    from flatmpc.roads import resolve_road

    sc = replace(qc.scenario, duration=0.5)
    road = resolve_road("bump", qc.system.nd)
    x0 = sc.initial_state_vector(qc.system, maps, road)
    for name in ("mpc-df", "dfff", "lqr"):
        refs = (None, Setpoint({"L": 0.0}), Setpoint({"L": [(0.0, 0.0), (0.2, 0.0)]}))
        runs = [simulate(qc.system, make_controller(name, qc.system, maps, sc, reference=ref), road, sc.duration,
                         sc.Ts, x0=x0) for ref in refs]
        for other in runs[1:]:
            np.testing.assert_array_equal(other.x, runs[0].x, err_msg=name)


@pytest.mark.parametrize("kind", ["steps", "plan"])
def test_linear_map_reference_term_is_the_tracking_gradient(loaded_model, derived_maps, kind):
    """Quarter car (linear state map): gs(ref) - gs(none) = Dv (-W' Qbar blockdiag(S) Zref - Rbar Vref) / c.

    Zref at t + i Ts (i = 1..Np), Vref at the middle of each hold interval, t + (i + 1/2) Ts.
    """
    qc = loaded_model("quarter_car")
    maps = derived_maps("quarter_car")
    ref = (Setpoint({"L": [(0.0, 0.0), (0.02, 0.01), (0.04, -0.005)]}) if kind == "steps"
           else plan_point_to_point(maps, {"L": 0.0}, {"L": 0.01}, T=0.05, t0=0.0))
    a = make_controller("mpc-df", qc.system, maps, qc.scenario)
    b = make_controller("mpc-df", qc.system, maps, qc.scenario, reference=ref)
    rng = np.random.default_rng(0)
    x = rng.normal(scale=1e-3, size=qc.system.nx)
    dbar = np.zeros(maps.n_dbar)
    t = 0.01
    a.step(t, x, dbar, np.zeros((0, maps.n_dbar)))
    b.step(t, x, dbar, np.zeros((0, maps.n_dbar)))
    Np, Ts = a.Np, a.options.Ts
    Z = ref.bind(maps).z(t + Ts * np.arange(1, Np + 1))
    V = ref.bind(maps).v(t + Ts * (np.arange(Np) + 0.5))
    W = np.kron(np.eye(Np), a.S) @ a.Psi
    g_ref = -(W.T @ a.Qbar @ np.kron(np.eye(Np), a.S) @ Z.reshape(-1) + a.Rbar @ V.reshape(-1))
    np.testing.assert_allclose(b.ws.gs - a.ws.gs, a.Dv * g_ref / a.cost_scale, rtol=1e-9,
                               atol=1e-12 * np.abs(a.ws.gs).max())
    assert np.max(np.abs(Z[:, 0])) > 0 and (kind == "steps" or np.max(np.abs(V)) > 0)  # the horizon sees it


def test_passive_and_skyhook_ignore_the_reference_and_say_so(loaded_model, derived_maps):
    qc = loaded_model("quarter_car")
    for name in ("passive", "skyhook"):
        ctrl = make_controller(name, qc.system, derived_maps("quarter_car"), qc.scenario,
                               reference=Setpoint({"L": 0.01}))
        assert "ignores the reference" in ctrl.describe()


def test_reference_options_are_validated(cubic):
    with pytest.raises(ConfigurationError, match="expected a reference"):
        MPCDFOptions(Ts=TS, Np=NP, Q={"q": 1.0}, R=1.0, reference={"y": 1.0})
    with pytest.raises(ConfigurationError, match=r"Scenario\.reference"):
        Scenario(cost=CostWeights(Q={}, R=1.0), reference=1.0)
    system, maps = cubic
    with pytest.raises(FlatMPCError, match="flat output in Setpoint"):
        make_controller("dfff", system, maps, _scenario(), reference=Setpoint({"q": 1.0}))


@pytest.mark.parametrize(("name", "hold", "rms_max"),
                         [("mpc-df", "inner_loop", 2e-4), ("mpc-df", "zoh", 1e-2), ("nmpc-ipopt", "zoh", 5e-3),
                          ("dfff", "inner_loop", 5e-3)])
def test_planned_trajectory_is_followed(cubic, name, hold, rms_max):
    """A rest-to-rest plan 1 -> 2 m: v_ref is the feedforward; MPC-DF with v held follows it to O(Ts^2)."""
    system, maps = cubic
    plan = plan_point_to_point(maps, {"y": Y0}, {"y": Y1}, T=2.0, t0=0.5)
    sc = _scenario(plan)
    x0 = plan.x(0.0)
    # MPC-DF predicts with the input the plant holds (the factories take it from the scenario's input_hold)
    kw = {"prediction_hold": "v" if hold == "inner_loop" else "u"} if name == "mpc-df" else {}
    r = simulate(system, make_controller(name, system, maps, sc, **kw), None, DURATION, TS, x0=x0,
                 options=SimulationOptions(input_hold=hold, maps=maps))
    assert not [e for e in r.events if e.kind == "hold_mismatch"]
    e = r.x[:, 1] - plan.z(r.t)[:, 0]
    assert np.all(r.status == 0)
    assert float(np.sqrt(np.mean(e**2))) < rms_max
    assert abs(e[-1]) < 5e-3 * (Y1 - Y0)


def test_nmpc_evaluate_with_a_reference_is_its_own_cost(cubic):
    """The rollout's cost with x_ref / v_ref at t + k Ts equals the NLP's optimum for the optimal plan."""
    system, maps = cubic
    ctrl = make_controller("nmpc-ipopt", system, maps, _scenario())
    x = STEP.bind(maps).x(0.0)
    dbar, pv = np.zeros(ctrl.n_dbar_orders), np.zeros((ctrl.n_preview, ctrl.n_dbar_orders))
    t = T_STEP - 0.5 * NP * TS  # the step is inside the horizon
    ctrl.step(t, x, dbar, pv)
    U = ctrl.plan()["U"]
    assert ctrl.evaluate(x, dbar, pv, U, t=t) == pytest.approx(ctrl.last_cost, rel=1e-6)
    assert ctrl.evaluate(x, dbar, pv, U, t=t) < ctrl.evaluate(x, dbar, pv, np.full_like(U, U[0, 0]), t=t)


def test_experiment_overrides_need_a_controller_by_name(loaded_model):
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(loaded_model("quarter_car"), duration=0.05)
    ctrl = exp.make_controller("dfff")
    with pytest.raises(ConfigurationError, match="apply to a controller built by name"):
        exp.run(ctrl, reference=Setpoint({"L": 0.0}))
    assert exp.run("dfff", reference=Setpoint({"L": 0.0})).n_steps == 10


def test_a_scenario_setpoint_at_a_singular_point_is_refused_before_any_run(tmp_path) -> None:
    """A coil heater held at ambient temperature needs zero current, where the voltage has no effect on the
    temperature (the decoupling 2 R i vanishes): the scenario's setpoint is refused, naming the state."""
    import pytest

    from flatmpc.experiment import Experiment
    from flatmpc.references.feasibility import ReferenceInputError

    (tmp_path / "coil_heater.py").write_text(
        "import casadi as ca\n"
        "from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal\n"
        "from flatmpc.references import Setpoint\n"
        "def build():\n"
        "    T, i, V = ca.SX.sym('T'), ca.SX.sym('i'), ca.SX.sym('V')\n"
        "    C, Rh, G, L, R, Ta = (ca.SX.sym(n) for n in ('C', 'Rh', 'G', 'L', 'R', 'Ta'))\n"
        "    return FlatSystem(name='coil_heater', states=[Signal(T, 'K', 'temperature', (295.0, 360.0)),\n"
        "                      Signal(i, 'A', 'coil current', (0.05, 3.0))],\n"
        "                      inputs=[Signal(V, 'V', 'voltage', (0.0, 24.0), limits=(0.0, 24.0))],\n"
        "                      parameters=[Parameter(C, 50.0, 'J/K'), Parameter(Rh, 4.0, 'ohm'),\n"
        "                                  Parameter(G, 0.5, 'W/K'), Parameter(L, 0.01, 'H'),\n"
        "                                  Parameter(R, 4.0, 'ohm'), Parameter(Ta, 300.0, 'K')],\n"
        "                      dynamics=[(Rh * i**2 - G * (T - Ta)) / C, (V - R * i) / L],\n"
        "                      flat_output=[T], output_names=['temp'])\n"
        "def scenario():\n"
        "    return Scenario(cost=CostWeights(Q={'T': 1.0}, R=1e-6), Ts=0.005, Np=10, duration=0.2,\n"
        "                    x0={'T': 320.0, 'i': 1.0}, reference=Setpoint({'temp': 300.0}))\n"
    )
    exp = Experiment.from_model(tmp_path / "coil_heater.py")
    with pytest.raises(ReferenceInputError, match=r"has no state in the verification box: the inverse state map finds "
                       r"no i in \[0.05, 3\] A for it"):
        exp.run("mpc-df")


def test_a_scenario_setpoint_whose_state_is_off_the_box_names_it_before_any_work(tmp_path, capfd) -> None:
    """A valve-fed chamber p' = k u sqrt(ps - p) - d p (ps = 150 bar, box p in [5, 145] bar) asked to hold 158 bar:
    the state exists, the input map has no value there; simulate refuses the scenario's setpoint before building
    the controller, naming the state and the box (it had said "a singular point" after the compile)."""
    from flatmpc.cli import main

    (tmp_path / "chamber.py").write_text(
        "import casadi as ca\n"
        "from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal\n"
        "from flatmpc.references import Setpoint\n"
        "def build():\n"
        "    p, u = ca.SX.sym('p'), ca.SX.sym('u')\n"
        "    k, d, ps = ca.SX.sym('k'), ca.SX.sym('d'), ca.SX.sym('ps')\n"
        "    return FlatSystem(name='chamber', states=[Signal(p, 'bar', 'pressure', (5.0, 145.0))],\n"
        "                      inputs=[Signal(u, '1', 'valve opening', (0.0, 1.0))],\n"
        "                      parameters=[Parameter(k, 40.0, 'bar/s'), Parameter(d, 0.5, '1/s'),\n"
        "                                  Parameter(ps, 150.0, 'bar')],\n"
        "                      dynamics=[k * u * ca.sqrt(ps - p) - d * p], flat_output=[p], output_names=['press'])\n"
        "def scenario():\n"
        "    return Scenario(cost=CostWeights(Q={'p': 1.0}, R=1e-3), Ts=0.01, Np=10, duration=0.5,\n"
        "                    x0={'p': 50.0}, reference=Setpoint({'press': [(0.0, 50.0), (0.1, 158.0)]}))\n"
    )
    code = main(["simulate", "--model", str(tmp_path / "chamber.py"), "--controller", "mpc-df"])
    err = capfd.readouterr().err
    assert code == 2 and "has no u: it maps to p = 158 bar, outside the verification box [5, 145] bar" in err, err

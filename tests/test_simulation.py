"""Closed-loop simulator: physics of the passive quarter car, the protocol plumbing, divergence, files.

The disturbances here are local (a (1 - cos) bump and a sine written in this file), so the
simulator is tested independently of flatmpc.roads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flatmpc.controllers.base import ControllerEvent, StepStatus
from flatmpc.controllers.baselines import PassiveController
from flatmpc.errors import ConfigurationError, DimensionError, DivergenceError, UnknownOptionError
from flatmpc.simulation import SimulationOptions, SimulationResult, simulate
from flatmpc.simulation.plant import hermite_matrix

# Table 1 of the paper (independent of the model file, for the reference integration)
MS, MU, KS, CS, KNS, CNS, KT = 216.75, 28.85, 21700.0, 1200.0, 2170.0, 120.0, 184000.0


@dataclass(frozen=True)
class CosBump:
    """zr = h/2 (1 - cos(2 pi (t - t0)/T)) on [t0, t0 + T], 0 elsewhere; analytic derivatives."""

    height: float = 0.05
    t0: float = 0.5
    T: float = 0.2
    name: str = "test-bump"
    nd: int = 1
    max_order: int = 4

    def scalar(self, t: float) -> float:
        if self.t0 <= t <= self.t0 + self.T:
            return 0.5 * self.height * (1.0 - np.cos(2 * np.pi * (t - self.t0) / self.T))
        return 0.0

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        w = 2 * np.pi / self.T
        inside = (t >= self.t0) & (t <= self.t0 + self.T)
        ph = w * (t - self.t0)
        out = np.zeros((t.size, order + 1, 1))
        for j in range(order + 1):
            if j == 0:
                val = 0.5 * self.height * (1.0 - np.cos(ph))
            else:  # d^j/dt^j of -h/2 cos(ph)
                val = -0.5 * self.height * w**j * np.cos(ph + j * np.pi / 2)
            out[:, j, 0] = np.where(inside, val, 0.0)
        return out


@dataclass(frozen=True)
class Sine:
    """zr = a sin(w t) with analytic derivatives (a fast road: d varies inside each step)."""

    a: float = 0.01
    w: float = 60.0
    name: str = "test-sine"
    nd: int = 1
    max_order: int = 6

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([self.a * self.w**j * np.sin(self.w * t + j * np.pi / 2) for j in range(order + 1)],
                        axis=1)[:, :, None]


def qc_rhs(t: float, x: np.ndarray, road: CosBump) -> np.ndarray:
    """The paper's eqs. 1-4 written out in numpy (independent of the CasADi model)."""
    zs, vs, zu, vu = x
    dz, dv = zs - zu, vs - vu
    fks = KS * dz + KNS * dz**3
    fcs = CS * dv + CNS * dv**2 * np.sign(dv)
    return np.array([vs, (-fks - fcs) / MS, vu, (-KT * zu + fks + fcs + KT * road.scalar(t)) / MU])


def energy(x: np.ndarray, zr: np.ndarray) -> np.ndarray:
    """Stored mechanical energy [J]: kinetic + suspension spring + tire spring."""
    zs, vs, zu, vu = x.T
    dz = zs - zu
    return 0.5 * MS * vs**2 + 0.5 * MU * vu**2 + 0.5 * KS * dz**2 + 0.25 * KNS * dz**4 + 0.5 * KT * (zu - zr) ** 2


@pytest.fixture(scope="module")
def qc(loaded_model):
    return loaded_model("quarter_car").system


@pytest.fixture(scope="module")
def bump_run(qc):
    road = CosBump()
    return road, simulate(qc, PassiveController(qc), road, 6.0, 0.005)


# ------------------------------------------------------------------------------ physics
def test_passive_bump_matches_independent_high_accuracy_integration(bump_run):
    road, res = bump_run
    # DOP853 at rtol 1e-11 on the exact bump, integrated piecewise so that no step straddles a
    # breakpoint of the road (zr'' jumps at the bump's ends).
    x = np.zeros(4)
    pieces = [(0.0, road.t0), (road.t0, road.t0 + road.T), (road.t0 + road.T, 6.0)]
    ref_t, ref_x = [], []
    for a, b in pieces:
        t_eval = res.t[(res.t >= a) & (res.t < b)] if b < 6.0 else res.t[res.t >= a]
        sol = solve_ivp(qc_rhs, (a, b), x, method="DOP853", rtol=1e-11, atol=1e-13, t_eval=t_eval, args=(road,),
                        dense_output=True)
        ref_t.append(sol.t)
        ref_x.append(sol.y.T)
        x = sol.sol(b)
    ref_t, ref_x = np.concatenate(ref_t), np.concatenate(ref_x)
    np.testing.assert_allclose(ref_t, res.t, atol=1e-12)
    peak_sim = np.max(np.abs(res.state("zs")))
    peak_ref = np.max(np.abs(ref_x[:, 0]))
    assert peak_sim > 0.01  # the bump really moved the chassis (3.8 cm for this 5 cm, 0.2 s bump)
    assert abs(peak_sim - peak_ref) < 1e-6
    # the whole chassis trajectory, not only its peak (measured 1.2e-9 m with 4 substeps; 1.6e-7 m
    # with 1 substep, so the bound also says that RK4's h^4 error is far below it)
    assert np.max(np.abs(res.state("zs") - ref_x[:, 0])) < 1e-6


def test_passive_bump_settles_back_to_zero(bump_run):
    _, res = bump_run
    last = res.t >= 5.5
    # body mode: zeta = cs / (2 sqrt(ks ms)) = 0.28, wn = 10 rad/s: e^(-2.8 * 5 s) ~ 1e-6 of the peak
    assert np.max(np.abs(res.x[last])) < 1e-5
    assert np.max(np.abs(res.q[res.t[:-1] >= 5.5])) < 1e-3  # quantities (accelerations in m/s^2) too


def test_passive_bump_energy_balance(qc):
    """E(t) - E(0) = work of the road on the tire - energy dissipated by the damper; E falls after the bump."""
    road = CosBump()
    res = simulate(qc, PassiveController(qc), road, 4.0, 0.001, options=SimulationOptions(substeps=2))
    zr, zr_d = res.d[:, 0, 0], res.d[:, 1, 0]
    E = energy(res.x, zr)
    dv = res.state("vs") - res.state("vu")
    p_damper = CS * dv**2 + CNS * np.abs(dv) ** 3  # >= 0: the damper only dissipates
    p_road = KT * (zr - res.state("zu")) * zr_d
    w_damper = np.trapezoid(p_damper, res.t)
    w_road = np.trapezoid(p_road, res.t)
    assert w_road > 100.0  # the bump put energy in (122.4 J, all of it dissipated by the damper)
    # The trapezoid rule on the 1 ms grid is the only approximation here; measured mismatch 5.6e-4 J,
    # i.e. 4.5e-6 of the dissipated energy. A wrong sign or a missing term would be O(1).
    assert abs((E[-1] - E[0]) - (w_road - w_damper)) < 1e-4 * w_damper
    after = res.t > road.t0 + road.T
    assert np.all(np.diff(E[after]) <= 1e-9 * E.max())  # no energy source once the road is flat
    assert E[-1] < 1e-4 * E.max()


def test_cvodes_and_rk4_agree_with_the_disturbance_varying_inside_the_step(qc):
    road = Sine()  # 60 rad/s: 0.3 rad per 5 ms step, the Hermite and stage treatments must both see it
    rk = simulate(qc, PassiveController(qc), road, 1.0, 0.005, options=SimulationOptions(substeps=8))
    cv = simulate(qc, PassiveController(qc), road, 1.0, 0.005, options=SimulationOptions(integrator="cvodes"))
    ref = solve_ivp(
        lambda t, x: qc_rhs_sine(t, x, road), (0, 1.0), np.zeros(4), method="DOP853", rtol=1e-11, atol=1e-13,
        t_eval=rk.t,
    ).y.T
    assert np.max(np.abs(ref[:, 2])) > 5e-3  # the wheel moves with the road
    assert np.max(np.abs(rk.x - ref)) < 1e-6
    assert np.max(np.abs(cv.x - ref)) < 1e-6
    # holding d constant over the step would be visibly wrong: a sanity check that the test can fail
    held = solve_ivp(
        lambda t, x: qc_rhs_sine(np.floor(t / 0.005) * 0.005, x, road), (0, 1.0), np.zeros(4), max_step=5e-4,
        t_eval=rk.t,
    ).y.T
    assert np.max(np.abs(held - ref)) > 1e-4


def qc_rhs_sine(t: float, x: np.ndarray, road: Sine) -> np.ndarray:
    zs, vs, zu, vu = x
    dz, dv = zs - zu, vs - vu
    fks = KS * dz + KNS * dz**3
    fcs = CS * dv + CNS * dv**2 * np.sign(dv)
    zr = road.a * np.sin(road.w * t)
    return np.array([vs, (-fks - fcs) / MS, vu, (-KT * zu + fks + fcs + KT * zr) / MU])


def test_hermite_matrix_interpolates_end_point_derivatives():
    H = hermite_matrix(3)
    rng = np.random.default_rng(0)
    data = rng.normal(size=6)
    c = H @ data
    poly = np.polynomial.Polynomial(c)
    for i in range(3):
        assert poly.deriv(i)(0.0) == pytest.approx(data[i], abs=1e-12)
        assert poly.deriv(i)(1.0) == pytest.approx(data[3 + i], abs=1e-12)


# ------------------------------------------------------------------------------ protocol plumbing
class Recorder:
    """A controller that records what it is given and returns a known input."""

    name = "recorder"

    def __init__(self, n_preview: int, n_orders: int, nu: int = 1, v: bool = False) -> None:
        self.n_preview, self.n_dbar_orders = n_preview, n_orders
        self.last_v = None
        self.last_status = StepStatus.OK
        self.events: list[ControllerEvent] = []
        self.seen: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self.resets = 0
        self._u = np.zeros(nu)
        self._v = v

    def reset(self) -> None:
        self.resets += 1
        self.seen = []
        self.events = []

    def step(self, t, x, dbar, preview):
        k = len(self.seen)
        self.seen.append((t, x.copy(), dbar.copy(), preview.copy()))
        assert not x.flags.writeable and not dbar.flags.writeable
        self._u[0] = 10.0 * k
        self.last_status = StepStatus.SATURATED if k % 2 else StepStatus.OK
        if self._v:
            self.last_v = np.array([-float(k)])
        if k == 3:
            self.events.append(ControllerEvent(k, t, "fallback", "test event"))
        return self._u  # reused buffer: the simulator must copy


def test_controller_sees_dbar_and_preview_derivative_major(qc):
    road = Sine(a=0.01, w=7.0)
    ctrl = Recorder(n_preview=3, n_orders=3, v=True)
    res = simulate(qc, ctrl, road, 0.1, 0.01)
    assert ctrl.resets == 1
    assert res.n_steps == 10 and len(ctrl.seen) == 10
    for k, (t, x, dbar, preview) in enumerate(ctrl.seen):
        assert t == pytest.approx(0.01 * k)
        np.testing.assert_array_equal(x, res.x[k])
        np.testing.assert_allclose(dbar, road.evaluate(np.array([t]), 2)[0, :, 0], rtol=1e-13)
        ts = t + 0.01 * np.arange(1, 4)
        np.testing.assert_allclose(preview, road.evaluate(ts, 2)[:, :, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(res.u[:, 0], 10.0 * np.arange(10))  # copied, not the reused buffer
    np.testing.assert_array_equal(res.v[:, 0], -np.arange(10.0))
    np.testing.assert_array_equal(res.status, [0, 3] * 5)
    assert [e.kind for e in res.events] == ["fallback"]
    assert res.step_time.shape == (10,) and np.all(res.step_time > 0) and np.all(res.step_time < 0.1)
    np.testing.assert_allclose(res.d[:, 0, 0], road.evaluate(res.t, 2)[:, 0, 0])
    assert res.d.shape == (11, 3, 1)


def test_no_preview_gives_an_empty_array_and_v_none(qc):
    ctrl = Recorder(n_preview=0, n_orders=1)
    res = simulate(qc, ctrl, None, 0.05, 0.01)
    assert all(p.shape == (0, 1) for *_, p in ctrl.seen)
    assert all(d.shape == (1,) for _, _, d, _ in ctrl.seen)
    assert res.v is None
    assert np.all(res.d == 0)


def test_quantities_are_evaluated_at_the_samples(qc, bump_run):
    _, res = bump_run
    zs, zu = res.state("zs")[:-1], res.state("zu")[:-1]
    np.testing.assert_allclose(res.quantity("suspension_deflection"), zs - zu, atol=1e-15)
    np.testing.assert_allclose(res.quantity("tire_deflection"), zu - res.disturbance("zr")[:-1], atol=1e-15)
    acc = np.gradient(res.state("vs"), res.t)[:-1]
    assert np.max(np.abs(res.quantity("chassis_acceleration") - acc)) < 0.02 * np.max(np.abs(acc))


def test_rejects_bad_arguments(qc):
    with pytest.raises(ConfigurationError, match="whole number"):
        simulate(qc, PassiveController(qc), None, 0.0123, 0.005)
    with pytest.raises(DimensionError):
        simulate(qc, PassiveController(qc), None, 0.1, 0.005, p=np.ones(3))
    with pytest.raises(UnknownOptionError):
        simulate(qc, PassiveController(qc), None, 0.1, 0.005, x0={"nope": 1.0})
    with pytest.raises(UnknownOptionError, match="valid: rk4, cvodes"):
        SimulationOptions(integrator="euler")  # type: ignore[arg-type]
    with pytest.raises(UnknownOptionError, match="zoh, inner_loop"):
        SimulationOptions(input_hold="foh")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="needs maps"):
        SimulationOptions(input_hold="inner_loop")
    with pytest.raises(ConfigurationError):
        SimulationOptions(substeps=0)
    with pytest.raises(ConfigurationError):
        SimulationOptions(divergence_limit=-1.0)
    with pytest.raises(ConfigurationError, match="flat_input_hold"):
        from flatmpc.flatness import derive_flatness

        opts = SimulationOptions(input_hold="inner_loop", maps=derive_flatness(qc))
        simulate(qc, PassiveController(qc), None, 0.1, 0.005, options=opts)


def test_divergence_limit_resolution(qc):
    assert SimulationOptions().state_limits(qc).tolist() == [1.5, 10.0, 1.5, 20.0]
    assert SimulationOptions(divergence_limit={"zs": 0.5}).state_limits(qc).tolist()[:2] == [0.5, np.inf]
    with pytest.raises(UnknownOptionError):
        SimulationOptions(divergence_limit={"zz": 0.5}).state_limits(qc)
    with pytest.raises(DimensionError):
        SimulationOptions(divergence_limit=(1.0, 2.0)).state_limits(qc)


class NaNAfter(Recorder):
    def step(self, t, x, dbar, preview):
        u = super().step(t, x, dbar, preview)
        if len(self.seen) > 5:
            u[0] = np.nan
        return u


def test_non_finite_input_raises_divergence_with_truncated_log(qc):
    with pytest.raises(DivergenceError, match=r"step 5 .*'recorder'.*non-finite input") as info:
        simulate(qc, NaNAfter(0, 1), CosBump(), 1.0, 0.01)
    err = info.value
    assert err.step == 5 and err.controller == "recorder"
    res = err.result
    assert isinstance(res, SimulationResult) and res.n_steps == 5 and res.x.shape == (6, 4)
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u)) and res.metadata["diverged"]


def test_divergence_names_the_controllers_events_before_it(qc):
    """A controller that fell back before diverging: the message says so, with the last event, not the gains."""
    with pytest.raises(DivergenceError) as info:
        simulate(qc, NaNAfter(0, 1), CosBump(), 1.0, 0.01)
    msg = str(info.value)
    assert "the controller reported 1 fallback event(s), the last at step 3 (fallback: test event)" in msg
    assert "gains" in msg.split("test event")[1]  # the gains come after the events' cause, not instead of it
    opts = SimulationOptions(divergence_limit={"zu": 0.02})
    with pytest.raises(DivergenceError, match=r"reported no event before it .*check its gains or poles"):
        simulate(qc, PassiveController(qc), CosBump(), 2.0, 0.005, options=opts)


def test_limit_violation_names_the_state_and_keep_going(qc):
    opts = SimulationOptions(divergence_limit={"zu": 0.02})
    with pytest.raises(DivergenceError, match=r"zu = .* m \(limit 0\.02\)") as info:
        simulate(qc, PassiveController(qc), CosBump(), 2.0, 0.005, options=opts)
    assert 100 < info.value.step < 140  # the 5 cm bump starts at 0.5 s (step 100)
    keep = SimulationOptions(divergence_limit={"zu": 0.02}, keep_going_on_divergence=True)
    res = simulate(qc, PassiveController(qc), CosBump(), 2.0, 0.005, options=keep)
    assert res.n_steps == 400 and not res.metadata["diverged"]
    assert [(e.kind, e.step) for e in res.events] == [("divergence", info.value.step)]
    non_finite = simulate(qc, NaNAfter(0, 1), None, 1.0, 0.01, options=keep)
    assert non_finite.n_steps == 5 and non_finite.metadata["diverged"]


# ------------------------------------------------------------------------------ files
@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_save_load_round_trip(tmp_path, qc, suffix):
    ctrl = Recorder(n_preview=1, n_orders=2, v=True)
    res = simulate(qc, ctrl, CosBump(t0=0.01), 0.1, 0.005)
    assert res.v is not None and len(res.events) == 1
    path = res.save(tmp_path / f"run{suffix}")
    back = SimulationResult.load(path)
    for name in ("t", "x", "u", "v", "d", "q", "step_time", "status", "p"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name), err_msg=name)
    assert back.status.dtype == np.int8
    for name in ("system_name", "controller_name", "Ts", "events", "state_names", "input_names",
                 "disturbance_names", "quantity_names", "quantity_units"):
        assert getattr(back, name) == getattr(res, name), name
    assert dict(back.metadata) == dict(res.metadata)
    if suffix == ".csv":
        header = path.read_text().splitlines()[0].split(",")
        assert header[:7] == ["t", "zs", "vs", "zu", "vu", "FA", "v_FA"]
        assert header[7:10] == ["zr", "zr_d1", "zr_d2"] and header[-2:] == ["step_time", "status"]
        assert len(path.read_text().splitlines()) == res.n_steps + 2  # header + one row per sample


def test_load_rejects_foreign_files(tmp_path):
    with pytest.raises(UnknownOptionError):
        SimulationResult.load(tmp_path / "x.txt")
    np.savez(tmp_path / "foreign.npz", a=np.zeros(2))
    with pytest.raises(ConfigurationError, match="not a flatmpc"):
        SimulationResult.load(tmp_path / "foreign.npz")
    (tmp_path / "lonely.csv").write_text("t\n0\n")
    with pytest.raises(ConfigurationError, match="sidecar"):
        SimulationResult.load(tmp_path / "lonely.csv")


def test_result_accessors_and_validation(bump_run):
    _, res = bump_run
    assert res.n_steps == 1200 and res.duration == pytest.approx(6.0)
    with pytest.raises(UnknownOptionError, match="zs, vs, zu, vu"):
        res.state("z_s")
    short = res.truncated(10)
    assert short.n_steps == 10 and short.x.shape == (11, 4)
    with pytest.raises(DimensionError):
        SimulationResult(**{**{f: getattr(res, f) for f in res.__dataclass_fields__}, "x": res.x[:-1]})

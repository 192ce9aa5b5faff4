"""The half car (models/half_car.py): its equations against Newton-Euler by hand, its per-axle flat
outputs' relative degree 4 by value, the derived maps, and MPC-DF, NMPC and DF-FF through compare
with the scenario's binding limits."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
import pytest

from flatmpc.compare import ComparisonResult, ControllerRun, compare
from flatmpc.flatness import FlatnessMaps
from flatmpc.model_loader import LoadedModel
from flatmpc.roads import AxleRoad, Bump

RNG_SEED = 20261223


@pytest.fixture(scope="module")
def model(loaded_model: Callable[[str], LoadedModel]) -> LoadedModel:
    return loaded_model("half_car")


def _params(model: LoadedModel) -> dict[str, float]:
    s = model.system
    return dict(zip(s.parameter_names, s.p_default, strict=True))


def _points(model: LoadedModel, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random (x, u, d) in the signals' ranges."""
    s = model.system
    rng = np.random.default_rng(RNG_SEED)

    def draw(sigs: tuple) -> np.ndarray:
        lo = np.array([g.range[0] for g in sigs])
        hi = np.array([g.range[1] for g in sigs])
        return lo + (hi - lo) * rng.random((n, len(sigs)))

    return draw(s.states), draw(s.inputs), draw(s.disturbances)


def _newton_euler(x: np.ndarray, u: np.ndarray, d: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """x' by hand: generalized forces from the corners' kinematic Jacobian (virtual work), M q'' = Q."""
    q, qd = x[[0, 1, 4, 5]], x[[2, 3, 6, 7]]            # (zc, theta, zuf, zur) and their rates

    def deflections(q: np.ndarray) -> np.ndarray:       # body corner minus wheel, small-angle corners
        zc, th, zuf, zur = q
        return np.array([zc - p["a"] * th - zuf, zc + p["b"] * th - zur])

    h = 1e-6
    Jd = np.column_stack([(deflections(q + h * e) - deflections(q - h * e)) / (2 * h) for e in np.eye(4)])
    D, Dd = deflections(q), Jd @ qd
    spring = np.array([p["ksf"] * D[0] + p["knf"] * D[0] ** 3, p["ksr"] * D[1] + p["knr"] * D[1] ** 3])
    cq = np.array([p["cnf"], p["cnr"]])
    damper = np.array([p["csf"], p["csr"]]) * Dd + cq * Dd**2 * np.sign(Dd)
    Q = Jd.T @ (u - spring - damper)                    # the suspension forces act along the deflections
    Q[2] -= p["ktf"] * (q[2] - d[0])                     # tires
    Q[3] -= p["ktr"] * (q[3] - d[1])
    qdd = Q / np.array([p["m"], p["J"], p["muf"], p["mur"]])
    return np.array([qd[0], qd[1], qdd[0], qdd[1], qd[2], qd[3], qdd[2], qdd[3]])


def test_dynamics_equal_newton_euler_by_hand(model: LoadedModel) -> None:
    s, p = model.system, _params(model)
    X, U, D = _points(model, 50)
    for x, u, d in zip(X, U, D, strict=True):
        f = np.array(s.f(x, u, d, s.p_default)).ravel()
        np.testing.assert_allclose(f, _newton_euler(x, u, d, p), rtol=1e-7, atol=1e-9)


def test_quantities_have_units_and_the_accelerations_are_the_dynamics(model: LoadedModel) -> None:
    s = model.system
    units = {q.name: q.unit for q in s.quantities}
    assert units["chassis_acceleration"] == "m/s^2" and units["pitch_acceleration"] == "rad/s^2"
    for axle in ("front", "rear"):
        assert units[f"{axle}_suspension_deflection"] == "m" and units[f"{axle}_tire_deflection"] == "m"
    X, U, D = _points(model, 20)
    q = ca.Function("q", [s.x, s.u, s.d, s.p], [ca.vertcat(*[qq.expression for qq in s.quantities])])
    names = list(s.quantity_names)
    for x, u, d in zip(X, U, D, strict=True):
        f = np.array(s.f(x, u, d, s.p_default)).ravel()
        val = np.array(q(x, u, d, s.p_default)).ravel()
        assert val[names.index("chassis_acceleration")] == pytest.approx(f[2], rel=1e-12)
        assert val[names.index("pitch_acceleration")] == pytest.approx(f[3], rel=1e-12)
        assert val[names.index("front_tire_deflection")] == pytest.approx(x[4] - d[0], rel=1e-12)


def _chain(model: LoadedModel, y: ca.SX, order: int) -> tuple[list[ca.SX], ca.SX]:
    """y, y', ..., y^(order) along the dynamics, and the road's derivative symbols (d', d'', d''')."""
    s = model.system
    dsyms = [s.d] + [ca.vertcat(*[ca.SX.sym(f"{n}_d{j}") for n in s.disturbance_names]) for j in (1, 2, 3)]
    out = [y]
    for _ in range(order):
        e = out[-1]
        de = ca.jtimes(e, s.x, s.f_expr)
        for j in range(3):
            de += ca.jtimes(e, dsyms[j], dsyms[j + 1])
        out.append(de)
    return out, ca.vertcat(dsyms[1], dsyms[2], dsyms[3])


def test_per_axle_outputs_have_relative_degree_four_by_value(model: LoadedModel) -> None:
    """y'' = -kt (zu - zr), y''' = -kt (vu - zr'), y'''' = -kt (zu'' - zr''): the inputs (and the
    springs and dampers) cancel between body and wheel by value; decoupling diag(ktf/muf, ktr/mur)."""
    s, p = model.system, _params(model)
    X, U, D = _points(model, 40)
    rng = np.random.default_rng(RNG_SEED + 1)
    for i, (axle, zu, vu) in enumerate((("f", 4, 6), ("r", 5, 7))):
        chain, dd = _chain(model, s.y_expr[i], 4)
        args = [s.x, s.u, s.d, dd, s.p]
        derivs = ca.Function("chain", args, chain[2:])
        jac = ca.Function("input_coefficients", args, [ca.jacobian(e, s.u) for e in chain[1:]])
        kt, mu = p[f"kt{axle}"], p[f"mu{axle}"]
        for x, u, d in zip(X, U, D, strict=True):
            road = rng.uniform(-1.0, 1.0, 6)  # (zrf', zrr', zrf'', zrr'', zrf''', zrr''')
            y2, y3, y4 = (float(v) for v in derivs(x, u, d, road, s.p_default))
            J1, J2, J3, J4 = (np.array(v, dtype=float).ravel() for v in jac(x, u, d, road, s.p_default))
            acc_u = float(np.array(s.f(x, u, d, s.p_default)).ravel()[vu])
            assert y2 == pytest.approx(-kt * (x[zu] - d[i]), rel=1e-9, abs=1e-9 * kt * 0.1)
            assert y3 == pytest.approx(-kt * (x[vu] - road[i]), rel=1e-9, abs=1e-9 * kt)
            assert y4 == pytest.approx(-kt * (acc_u - road[2 + i]), rel=1e-9, abs=1e-9 * kt * 10)
            assert np.all(J1 == 0.0)
            assert np.max(np.abs(J2)) < 1e-12 and np.max(np.abs(J3)) < 1e-9 * kt / mu
            np.testing.assert_allclose(J4, [kt / mu, 0.0] if axle == "f" else [0.0, kt / mu], rtol=1e-9,
                                       atol=1e-9 * kt / mu)


def test_the_corner_combination_is_flat_only_at_dynamic_index_one(model: LoadedModel) -> None:
    """m_sf zsf + muf zuf: its second derivative holds Ff (m_sf/m + m_sf a^2/J - 1) + Fr (m_sf/m -
    m_sf a b/J), both zero only for J = m a b, where the corner combination is y_f."""
    s, p = model.system, _params(model)
    m, a, b = p["m"], p["a"], p["b"]
    m_sf = m * b / (a + b)
    zc, th, zuf = s.x[0], s.x[1], s.x[4]
    corner = m_sf * (zc - a * th) + p["muf"] * zuf
    ydd = _chain(model, corner, 2)[0][2]
    coef = ca.Function("c", [s.x, s.u, s.d, s.p], [ca.jacobian(ydd, s.u)])
    X, U, D = _points(model, 5)
    iJ = s.parameter_names.index("J")
    for J in (p["J"], m * a * b):
        pv = s.p_default.copy()
        pv[iJ] = J
        for x, u, d in zip(X, U, D, strict=True):
            c = np.array(coef(x, u, d, pv)).ravel()
            expected = [m_sf / m + m_sf * a**2 / J - 1.0, m_sf / m - m_sf * a * b / J]
            np.testing.assert_allclose(c, expected, rtol=1e-9, atol=1e-12)
        if J == p["J"]:
            assert np.min(np.abs(expected)) > 0.02  # the default body: both inputs in zsf''
    assert p["J"] / (m * a * b) == pytest.approx(0.908, abs=1e-3)  # dynamic index of the default body
    assert p["J"] / (m * b) == pytest.approx(1.181, abs=1e-3)  # rear axle's centre of percussion [m from the CoM]


def test_scenario_road_gives_both_channels_with_the_wheelbase_delay(model: LoadedModel) -> None:
    road = model.scenario.road
    p = _params(model)
    assert isinstance(road, AxleRoad) and isinstance(road.road, Bump)
    assert road.wheelbase == pytest.approx(p["a"] + p["b"])
    assert road.delay == pytest.approx((p["a"] + p["b"]) / road.road.speed)
    assert model.scenario.Ts == 0.005


def test_derivation_relative_degrees_four_and_four_verified(derived_maps: Callable[[str], FlatnessMaps]) -> None:
    maps = derived_maps("half_car")
    assert maps.relative_degrees == (4, 4)
    assert maps.verification.passed, maps.verification.message
    assert maps.n_dbar_orders == 3  # zr, zr', zr'' of both axles
    B = np.array(maps.decoupling(np.zeros(8), np.zeros(2), np.zeros(maps.n_dbar), maps.system.p_default))
    np.testing.assert_allclose(B, np.diag([200000.0 / 40.0, 200000.0 / 45.0]), rtol=1e-9, atol=1e-6)



def test_to_flat_is_linear_in_the_state_by_value(
    model: LoadedModel, derived_maps: Callable[[str], FlatnessMaps]
) -> None:
    """z = M x + N dbar: the derived to_flat's Jacobian in x is the same at every point (the springs'
    terms cancel in y'' by value), and x = 0, dbar = 0 maps to z = 0."""
    maps = derived_maps("half_car")
    s = maps.system
    Jx = ca.Function("Jx", [s.x, maps.dbar, s.p], [ca.jacobian(maps.z_expr, s.x)])
    X, _, _ = _points(model, 20)
    rng = np.random.default_rng(RNG_SEED + 2)
    J0 = np.array(Jx(np.zeros(8), np.zeros(maps.n_dbar), s.p_default))
    for x in X:
        Jk = np.array(Jx(x, rng.uniform(-0.1, 0.1, maps.n_dbar), s.p_default))
        assert np.max(np.abs(Jk - J0)) <= 1e-12 * np.max(np.abs(J0))
    z0 = np.array(maps.to_flat(np.zeros(8), np.zeros(maps.n_dbar), s.p_default)).ravel()
    assert np.max(np.abs(z0)) <= 1e-12 * np.max(np.abs(J0))


def test_state_map_is_classified_linear(derived_maps: Callable[[str], FlatnessMaps]) -> None:
    assert derived_maps("half_car").state_map_kind == "linear"


F_LIMIT, TRAVEL_LIMIT = 2000.0, 0.06
"""The scenario's actuator [N] and travel [m] limits."""


def _check_physics(res: ComparisonResult) -> None:
    """Every run of a comparison: complete, bounded, inside the input limits, a finite cost."""
    for r in res.runs:
        x = r.result.x
        assert not r.diverged and r.result.n_steps == 200, r.name
        assert np.all(np.isfinite(x)) and np.max(np.abs(x[:, [0, 4, 5]])) < 0.2, r.name  # heights [m]
        assert np.max(np.abs(x[:, 1])) < 0.1, r.name  # pitch [rad]
        assert np.all(np.abs(r.result.u) <= F_LIMIT * (1 + 1e-12)), r.name
        assert np.isfinite(r.cost) and r.cost > 0, r.name


def _check_limits_bind_and_hold(r: ControllerRun) -> None:
    """Both actuators saturate, both travel limits are reached and held (to 10 um)."""
    qn = r.result.quantity_names
    assert r.status_counts.get("FALLBACK", 0) == 0, r.name
    for axle, k in (("front", 0), ("rear", 1)):
        defl = r.result.q[:, qn.index(f"{axle}_suspension_deflection")]
        assert np.max(np.abs(defl)) > TRAVEL_LIMIT - 1e-3, (r.name, axle)
        assert r.violations[f"{axle}_suspension_deflection"][1] < 1e-5, (r.name, axle)
        assert np.sum(np.abs(r.result.u[:, k]) >= F_LIMIT - 1e-6) >= 3, (r.name, axle)


@pytest.mark.slow
def test_compare_nmpc_and_dfff_with_binding_limits() -> None:
    """NMPC (IPOPT) and DF-FF on the scenario (bump at 90 km/h, +-2 kN, travel +-6 cm): bounded, inside
    the input limits; NMPC saturates both actuators and holds both travel limits at 6 cm; DF-FF, with
    no limits in its law, saturates and leaves the travel limit by more than 1 cm."""
    res = compare("half_car", ["nmpc-ipopt", "dfff", "passive"])
    _check_physics(res)
    _check_limits_bind_and_hold(res.run("nmpc-ipopt"))
    dfff = res.run("dfff")
    assert dfff.status_counts.get("SATURATED", 0) > 0
    assert dfff.violations["front_suspension_deflection"][1] > 0.01
    assert res.run("nmpc-ipopt").cost < res.run("passive").cost


@pytest.mark.slow
def test_compare_mpc_df_nmpc_dfff_with_binding_limits() -> None:
    """MPC-DF beside NMPC and DF-FF: the same physics, both limits binding and held by MPC-DF too,
    its closed-loop cost within 20 % of NMPC's."""
    res = compare("half_car", ["mpc-df", "nmpc-ipopt", "dfff"])
    _check_physics(res)
    for name in ("mpc-df", "nmpc-ipopt"):
        _check_limits_bind_and_hold(res.run(name))
    ratio = res.run("mpc-df").cost / res.run("nmpc-ipopt").cost
    assert 0.8 < ratio < 1.2, ratio

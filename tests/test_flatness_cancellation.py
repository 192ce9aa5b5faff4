"""Flat outputs whose input terms cancel only algebraically, and inverses that hold on their box.

The systems are the tests' own (``tests/natural_models/``), written in the coordinates an engineer
measures: a reaction-wheel pendulum through its pivot momentum (torque input, and voltage input
with the motor current as a state), a three-mass isolation stack in stroke and deflection
coordinates, a MIMO chain with an internal and an external actuator, a DC motor with tanh friction
and a magnetic levitation. Before the derivation decided relative degrees by value, the momentum
outputs and the MIMO chain were rejected as not flat, and the last two failed their own inverse
inside the box they had been verified on.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem
from flatmpc.errors import ConfigurationError, DimensionError, FlatnessDomainError, NotFlatError
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.inverse import solve_equations
from flatmpc.flatness.sampling import box_ranges
from flatmpc.flatness.verify import round_trip_errors
from flatmpc.model_loader import load_model

MODELS = Path(__file__).with_name("natural_models")

CANCELLING = {  # model -> relative degrees
    "reaction_wheel": (3,),
    "wheel_motor": (4,),
    "two_actuator_chain": (4, 2),
}
ALL = {**CANCELLING, "isolation_stack": (6,), "tanh_motor": (3,), "maglev": (3,)}


def _system(name: str) -> FlatSystem:
    return load_model(str(MODELS / f"{name}.py")).system


def _dense_points(maps, n: int, seed: int, box=None) -> np.ndarray:
    s = maps.system
    names = s.state_names + s.input_names + maps.dbar_names
    r = box_ranges(s, maps.dbar_names, box)
    lo = np.array([r[k][0] for k in names])
    hi = np.array([r[k][1] for k in names])
    return lo[:, None] + (hi - lo)[:, None] * np.random.default_rng(seed).random((len(names), n))


def test_the_minimal_case_has_relative_degree_2() -> None:
    q, p, u = ca.SX.sym("q"), ca.SX.sym("p"), ca.SX.sym("u")
    sys_ = FlatSystem(name="minimal", states=[q, p], inputs=[u], dynamics=[p + 2 * u / 3, -u],
                      flat_output=[1.5 * q + p])
    maps = derive_flatness(sys_)
    assert maps.relative_degrees == (2,)
    assert maps.verification.passed, maps.verification.message
    assert not ca.depends_on(maps.z_expr, sys_.u)  # y' = 1.5 p: the input was removed, not carried along
    assert maps.cancellations == (("y0", 1, ("u",)),)
    assert "cancel algebraically" in maps.summary()


@pytest.mark.parametrize("name", sorted(ALL))
def test_natural_coordinates_derive_and_verify(name: str) -> None:
    sys_ = _system(name)
    maps = derive_flatness(sys_)
    assert maps.relative_degrees == ALL[name]
    assert maps.verification.passed, maps.verification.message
    assert maps.verification.n_samples >= 1024
    assert not ca.depends_on(maps.z_expr, sys_.u)
    # every inverse here is block-triangular: one explicit SX expression, no rootfinder
    assert maps.state_map_explicit and maps.input_map_explicit
    assert "block-triangular solve" in maps.state_map_note


@pytest.mark.parametrize("name", sorted(CANCELLING))
def test_the_input_cancels_only_by_value(name: str) -> None:
    """The outputs' first derivative still contains the input (or a state) symbolically."""
    sys_ = _system(name)
    maps = derive_flatness(sys_)
    y = sys_.y_expr
    ydot = ca.jtimes(y, sys_.x, sys_.f_expr)
    removed = {n for _, _, names in maps.cancellations for n in names}
    syms = {n: s for n, s in zip(sys_.state_names + sys_.input_names, ca.vertsplit(ca.vertcat(sys_.x, sys_.u)),
                                 strict=True)}
    assert removed, "no cancellation recorded"
    assert any(ca.depends_on(ca.simplify(ydot), syms[n]) for n in removed) or name == "two_actuator_chain"


@pytest.mark.parametrize("name", sorted(ALL))
def test_the_inverse_holds_on_every_point_of_an_accepted_box(name: str) -> None:
    maps = derive_flatness(_system(name))
    assert maps.verification.passed
    err = round_trip_errors(maps, _dense_points(maps, 10_000, seed=11))
    worst = max(float(np.max(err[k])) for k in ("x", "u", "v"))
    assert worst < 1e-8, f"{name}: worst round trip {worst:.3g} on 10^4 points of the accepted box"


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_box_where_the_inverse_fails_on_one_percent_is_rejected_naming_a_point(seed: int) -> None:
    """The levitation's current box widened to i in [-0.0125, 2.5] A: i and -i have the same flat coordinates, so
    the bracket on the box has no sign change for |i| < 0.0125 A and the inverse finds no solution on 1 % of it."""
    sys_ = _system("maglev")
    box = {"i": (-0.0125, 2.5)}
    maps = derive_flatness(sys_, box=box, seed=seed)
    dense = round_trip_errors(maps, _dense_points(maps, 10_000, seed=5, box=box))
    share = float(np.mean(dense["x"] >= 1e-8))
    assert 0.005 < share < 0.02  # the premise: about 1 % of a dense sample fails
    ver = maps.verification
    assert not ver.passed
    assert ver.worst_map == "from_flat" and ver.worst_point is not None
    assert "from_flat fails on" in ver.message and "i = " in ver.message
    point = ver.worst_point
    W = np.array([[point[k]] for k in (*sys_.state_names, *sys_.input_names)])
    assert round_trip_errors(maps, W)["x"][0] >= 1e-8  # the named point does fail
    assert abs(point["i"]) < 0.0125


def test_the_derivative_of_the_explicit_inverse_is_the_implicit_functions() -> None:
    maps = derive_flatness(_system("reaction_wheel"))
    rng = np.random.default_rng(3)
    x = np.array([0.4, -1.0, 30.0])
    z = np.asarray(maps.to_flat(x, [], maps.system.p_default), dtype=float).reshape(-1)
    x0, S, _ = maps.linearize_state_map(z, [])
    np.testing.assert_allclose(x0, x, rtol=1e-12)
    # finite differences of the explicit from_flat Function against S = (dz/dx)^-1
    for _ in range(3):
        dz = rng.normal(size=3) * 1e-6 * (1 + np.abs(z))
        xp = np.asarray(maps.from_flat(z + dz, [], maps.system.p_default), dtype=float).reshape(-1)
        np.testing.assert_allclose(xp - x, S @ dz, rtol=1e-4, atol=1e-12)
    J = ca.Function("J", [maps.system.x, maps.system.p], [ca.jacobian(maps.z_expr, maps.system.x)])
    np.testing.assert_allclose(S, np.linalg.inv(np.asarray(J(x, maps.system.p_default), dtype=float)), rtol=1e-9,
                               atol=1e-12)


def test_checked_evaluations_raise_flatness_domain_errors() -> None:
    maps = derive_flatness(_system("maglev"))
    # a gap acceleration above g needs an imaginary current: no state has these flat coordinates
    with pytest.raises(FlatnessDomainError, match=r"from_flat: no state of 'maglev' has the flat coordinates "
                                                  r"gap = 0\.01.*gap_d2 = 12") as info:
        maps.evaluate_state([0.01, 0.0, 12.0])
    assert info.value.point["gap_d2"] == 12.0 and info.value.map_name == "from_flat"
    x = maps.evaluate_state([0.01, 0.0, 0.0])
    np.testing.assert_allclose(x[2], 0.01 * np.sqrt(0.05 * 9.81 / 1e-4), rtol=1e-10)
    u = maps.evaluate_input(x, [0.0])
    np.testing.assert_allclose(u, [10.0 * x[2]], rtol=1e-10)  # at rest: u = R i
    with pytest.raises(FlatnessDomainError, match=r"input_map: .*decoupling matrix dy\^\(r\)/du is singular"):
        maps.evaluate_input([0.01, 0.0, 0.0], [1.0])  # no current: the coil has no grip on the ball
    with pytest.raises(ConfigurationError, match=r"evaluate_state: expected finite z"):
        maps.evaluate_state([np.nan, 0.0, 0.0])
    with pytest.raises(DimensionError, match=r"x: expected shape \(3,\)"):
        maps.evaluate_input([0.01, 0.0], [1.0])


def test_not_flat_output_is_still_rejected_with_the_value_test() -> None:
    """Momentum of the wheel alone (Jw (w + Omega)) is the motor torque's integral: relative degree 1 < 3."""
    sys_ = _system("reaction_wheel")
    _, w, Om = ca.vertsplit(sys_.x)
    Jw = sys_.p[1]
    other = FlatSystem(name="wheel_momentum", states=list(sys_.states), inputs=list(sys_.inputs),
                       parameters=list(sys_.parameters), dynamics=ca.vertsplit(sys_.f_expr),
                       flat_output=[Jw * (w + Om)])
    with pytest.raises(NotFlatError) as info:
        derive_flatness(other)
    assert info.value.relative_degrees == (1,)


def test_a_coupled_block_is_solved_by_newton_homotopy_quietly(capfd: pytest.CaptureFixture[str]) -> None:
    w = ca.SX.sym("w", 3)
    z = ca.SX.sym("z", 3)
    F = ca.vertcat(w[0] + 0.3 * w[0] ** 3 + 0.6 * ca.sin(w[1]), w[1] + 0.3 * w[1] ** 3 + 0.6 * ca.sin(w[0]),
                   w[2] ** 3 + w[2] + 0.1 * w[0] * w[1])
    lo, hi = -2.0 * np.ones(3), 2.0 * np.ones(3)
    inv = solve_equations(F - z, w, [z], ["z"], lo, hi, np.zeros(3), "coupled", "w")
    assert not inv.explicit and any(b.startswith("Newton homotopy") for b in inv.blocks)
    f = ca.Function("f", [w], [F])
    W = np.random.default_rng(0).uniform(-1.9, 1.9, (3, 200))
    Z = np.asarray(f.map(200)(W), dtype=float)
    np.testing.assert_allclose(np.asarray(inv.function.map(200)(Z), dtype=float), W, atol=1e-9)
    far = np.array([5.0, -4.0, 3.0])  # far outside the box: the homotopy from the centre still finds it
    np.testing.assert_allclose(np.asarray(inv.function(np.asarray(f(far)).reshape(-1)), dtype=float).reshape(-1),
                               far, rtol=1e-10)
    t = ca.SX.sym("t", 2)
    G = ca.vertcat(ca.tanh(t[0]) + 0.1 * ca.sin(t[1]), ca.tanh(t[1]) + 0.1 * ca.sin(t[0]))  # bounded: |G| < 1.1
    zt = ca.SX.sym("zt", 2)
    inv2 = solve_equations(G - zt, t, [zt], ["z"], -np.ones(2), np.ones(2), np.zeros(2), "bounded", "t")
    assert not inv2.explicit
    assert np.all(np.isnan(np.asarray(inv2.function([5.0, 5.0]), dtype=float)))  # no solution: NaN, no raise
    assert "casadi" not in capfd.readouterr().err.lower()


def test_a_scalar_block_finds_its_bracket_next_to_a_domain_boundary() -> None:
    """sqrt(h) has no value below 0: the bracket grows on the upper side alone."""
    h = ca.SX.sym("h")
    z = ca.SX.sym("z")
    inv = solve_equations(ca.sqrt(h) + h - z, h, [z], ["z"], np.array([0.0]), np.array([1.0]), np.array([0.5]),
                          "root", "h")
    assert inv.explicit
    for hv in (0.0, 0.3, 1.0, 5.0, 60.0):  # inside the box, and far above it
        np.testing.assert_allclose(float(inv.function(np.sqrt(hv) + hv)), hv, rtol=1e-12, atol=1e-14)


def test_derivation_is_quiet(capfd: pytest.CaptureFixture[str]) -> None:
    for name in sorted(ALL):
        derive_flatness(_system(name))
    derive_flatness(_system("maglev"), box={"i": (-0.0125, 2.5)})
    err = capfd.readouterr().err
    assert "CasADi" not in err and "NaN detected" not in err

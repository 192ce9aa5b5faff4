"""Flatness maps of every bundled model and of small synthetic systems: round trips, kinds,
dbar layout, Brunovsky pair, linearization, and one test per derivation error message."""

from __future__ import annotations

import math
from collections.abc import Callable

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatmpc.errors import ConfigurationError, FlatnessDomainError, NameClashError, NotFlatError, UnknownOptionError
from flatmpc.flatness import FlatnessMaps, derive_flatness
from flatmpc.model_loader import bundled_models
from flatmpc.system import FlatSystem, Parameter, Signal

MODELS = bundled_models()
SETTINGS = settings(derandomize=True, max_examples=40, deadline=None)


def test_the_three_models_are_bundled() -> None:
    assert {"quarter_car", "flexible_joint", "two_link_arm"} <= set(MODELS)


def _draw_box(draw: st.DrawFn, names: tuple[str, ...], ranges: dict[str, tuple[float, float]]) -> np.ndarray:
    return np.array([draw(st.floats(*ranges[n], allow_nan=False)) for n in names], dtype=float)


def _ranges(maps: FlatnessMaps) -> dict[str, tuple[float, float]]:
    sys_ = maps.system
    r = {s.name: s.range for s in (*sys_.states, *sys_.inputs, *sys_.disturbances)}
    for n in maps.dbar_names:
        r.setdefault(n, r[n.rsplit("_d", 1)[0]])
    return r


@pytest.mark.parametrize("name", MODELS)
def test_verification_passes_for_every_model(derived_maps: Callable[[str], FlatnessMaps], name: str) -> None:
    ver = derived_maps(name).verification
    assert ver.passed
    assert ver.round_trip_state < 1e-12 and ver.round_trip_input < 1e-12
    assert ver.decoupling_singular_fraction == 0.0
    assert ver.decoupling_rank_min == derived_maps(name).system.nu


@pytest.mark.parametrize("name", MODELS)
def test_round_trips_on_random_points(derived_maps: Callable[[str], FlatnessMaps], name: str) -> None:
    maps = derived_maps(name)
    ranges = _ranges(maps)
    sys_ = maps.system
    p = sys_.p_default

    @SETTINGS
    @given(data=st.data())
    def check(data: st.DataObject) -> None:
        x = _draw_box(data.draw, sys_.state_names, ranges)
        u = _draw_box(data.draw, sys_.input_names, ranges)
        dbar = _draw_box(data.draw, maps.dbar_names, ranges)
        z = np.array(maps.to_flat(x, dbar, p)).ravel()
        x_back = np.array(maps.from_flat(z, dbar, p)).ravel()
        np.testing.assert_allclose(x_back, x, rtol=1e-9, atol=1e-12)
        v = np.array(maps.flat_input(x, u, dbar, p)).ravel()
        u_back = np.array(maps.input_map(x, v, dbar, p)).ravel()
        v_back = np.array(maps.flat_input(x, u_back, dbar, p)).ravel()
        np.testing.assert_allclose(v_back, v, rtol=1e-9, atol=1e-9 * (1 + np.abs(v).max()))
        np.testing.assert_allclose(u_back, u, rtol=1e-8, atol=1e-10 * (1 + np.abs(u).max()))

    check()


@pytest.mark.parametrize("name", MODELS)
def test_brunovsky_pair_and_exact_zoh(derived_maps: Callable[[str], FlatnessMaps], name: str) -> None:
    maps = derived_maps(name)
    Ts = 0.01
    Ad, Bd = maps.brunovsky_discrete(Ts)
    start = 0
    for i, r in enumerate(maps.relative_degrees):
        block = slice(start, start + r)
        # chain of r integrators: Ad[j, k] = Ts^(k-j)/(k-j)!, Bd[j] = Ts^(r-j)/(r-j)!
        expected_A = np.array([[Ts ** (k - j) / math.factorial(k - j) if k >= j else 0.0 for k in range(r)]
                               for j in range(r)])
        expected_B = np.array([Ts ** (r - j) / math.factorial(r - j) for j in range(r)])
        np.testing.assert_allclose(Ad[block, block], expected_A, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(Bd[block, i], expected_B, rtol=1e-12, atol=1e-18)
        assert np.all(maps.A[block, block] == np.diag(np.ones(r - 1), 1))
        start += r
    assert maps.A.shape == (maps.system.nx, maps.system.nx) and maps.B.shape == (maps.system.nx, maps.system.nu)
    assert np.count_nonzero(maps.B) == maps.system.nu


@pytest.mark.parametrize("name", MODELS)
def test_linearize_state_map_matches_finite_differences(derived_maps: Callable[[str], FlatnessMaps], name: str) -> None:
    maps = derived_maps(name)
    sys_ = maps.system
    rng = np.random.default_rng(7)
    ranges = _ranges(maps)
    x = np.array([rng.uniform(*ranges[n]) * 0.5 for n in sys_.state_names])
    dbar = np.array([rng.uniform(*ranges[n]) * 0.5 for n in maps.dbar_names])
    z = np.array(maps.to_flat(x, dbar, sys_.p_default)).ravel()
    x0, S, Dr = maps.linearize_state_map(z, dbar)
    np.testing.assert_allclose(x0, x, rtol=1e-9, atol=1e-12)
    assert S.shape == (sys_.nx, sys_.nx) and Dr.shape == (sys_.nx, maps.n_dbar)
    for k in range(sys_.nx):  # central differences, step 1e-6 relative to |z_k|
        h = 1e-6 * max(1.0, abs(z[k]))
        dz = np.zeros(sys_.nx)
        dz[k] = h
        fd = (np.array(maps.from_flat(z + dz, dbar, sys_.p_default)).ravel()
              - np.array(maps.from_flat(z - dz, dbar, sys_.p_default)).ravel()) / (2 * h)
        rounding = 10 * np.finfo(float).eps * (1.0 + np.abs(x).max()) / h  # of the central difference itself
        np.testing.assert_allclose(S[:, k], fd, rtol=1e-5, atol=1e-8 * np.abs(S).max() + rounding)
    if maps.state_map_kind == "linear":
        S_lin, Dr_lin = maps.state_map_matrices()
        np.testing.assert_allclose(S, S_lin, rtol=1e-12, atol=1e-14 * np.abs(S_lin).max())
        np.testing.assert_allclose(Dr, Dr_lin, rtol=1e-12, atol=1e-14 * max(np.abs(Dr_lin).max(initial=0.0), 1.0))


def test_kinds_of_the_bundled_models(derived_maps: Callable[[str], FlatnessMaps]) -> None:
    fj, arm = derived_maps("flexible_joint"), derived_maps("two_link_arm")
    assert fj.relative_degrees == (4,) and fj.state_map_kind == "nonlinear" and fj.input_map_kind == "affine"
    assert "block-triangular solve" in fj.state_map_note and "block-triangular solve" in fj.summary()
    assert fj.state_map_explicit and fj.input_map_explicit
    assert fj.n_dbar_orders == 0 and fj.dbar_names == () and fj.dbar.shape == (0, 1)
    assert fj.z_names == ("theta", "theta_d1", "theta_d2", "theta_d3") and fj.v_names == ("theta_d4",)
    assert arm.relative_degrees == (2, 2) and arm.state_map_kind == "linear" and arm.input_map_kind == "affine"
    assert arm.z_names == ("shoulder", "shoulder_d1", "elbow", "elbow_d1")
    S, Dr = arm.state_map_matrices()
    np.testing.assert_array_equal(S, np.eye(4)[:, [0, 2, 1, 3]])  # x = (q1, q2, w1, w2), z = (q1, w1, q2, w2)
    assert Dr.shape == (4, 0)


def test_state_map_matrices_refuses_a_nonlinear_map(derived_maps: Callable[[str], FlatnessMaps]) -> None:
    with pytest.raises(ConfigurationError, match=r"expected a linear state map.*nonlinear.*linearize_state_map"):
        derived_maps("flexible_joint").state_map_matrices()


# ------------------------------------------------------------------ synthetic systems
def _two_disturbances() -> FlatSystem:
    """x1' = x2 + a, x2' = u + b with y = x1: y'' = u + b + a_d1, so dbar = [a, b, a_d1, b_d1]."""
    x1, x2, u, a, b = (ca.SX.sym(n) for n in ("x1", "x2", "u", "a", "b"))
    return FlatSystem(name="two_d", states=[x1, x2], inputs=[u], disturbances=[a, b],
                      dynamics=[x2 + a, u + b], flat_output=[x1])


def test_dbar_is_derivative_major_for_two_disturbances() -> None:
    maps = derive_flatness(_two_disturbances())
    assert maps.dbar_names == ("a", "b", "a_d1", "b_d1")
    assert maps.n_dbar_orders == 2 and maps.n_dbar == 4
    np.testing.assert_array_equal(maps.stack_dbar([[1.0, 2.0], [3.0, 4.0]]), [1.0, 2.0, 3.0, 4.0])
    v = float(maps.flat_input([0.3, -0.2], [1.5], maps.stack_dbar([[0.1, 0.7], [-0.4, 9.0]]), []))
    assert v == pytest.approx(1.5 + 0.7 - 0.4, rel=1e-15)  # u + b + a'; b' does not enter
    x = np.array(maps.from_flat([1.0, 2.0], [0.5, 0.0, 0.0, 0.0], [])).ravel()
    np.testing.assert_allclose(x, [1.0, 1.5], rtol=1e-15)  # x2 = y' - a


def test_stack_dbar_shape_message() -> None:
    maps = derive_flatness(_two_disturbances())
    with pytest.raises(ValueError, match=r"expected d_orders of shape \(2, 2\).*received \(3,\)"):
        maps.stack_dbar([1.0, 2.0, 3.0])


def test_affine_state_map_with_disturbance_dependent_coefficients() -> None:
    x1, x2, u, w = (ca.SX.sym(n) for n in ("x1", "x2", "u", "w"))
    sys_ = FlatSystem(name="aff", states=[x1, x2], inputs=[u], disturbances=[w],
                      dynamics=[x2, u - x1], flat_output=[(2 + ca.sin(w)) * x1])
    maps = derive_flatness(sys_)
    assert maps.state_map_kind == "affine" and maps.verification.passed
    assert maps.dbar_names == ("w", "w_d1", "w_d2")


def test_nonlinear_input_map_uses_newton() -> None:
    x1, x2, u = (ca.SX.sym(n) for n in ("x1", "x2", "u"))
    sys_ = FlatSystem(name="sinh_in", states=[x1, x2], inputs=[Signal(u, range=(-1.0, 1.0))],
                      dynamics=[x2, ca.sinh(u) + x1], flat_output=[x1])
    maps = derive_flatness(sys_)
    assert maps.input_map_kind == "nonlinear" and "Newton" in maps.input_map_note
    assert maps.verification.passed and maps.verification.round_trip_input < 1e-12
    u_back = float(maps.input_map([0.2, 0.0], [math.sinh(0.8) + 0.2], [], []))
    assert u_back == pytest.approx(0.8, rel=1e-12)


def test_box_overrides_the_sampling_ranges() -> None:
    sys_ = _two_disturbances()
    maps = derive_flatness(sys_, box={"x1": (10.0, 11.0), "a_d1": (-5.0, 5.0)}, n_samples=8, seed=3)
    assert maps.verification.n_samples == 8 and maps.verification.seed == 3 and maps.verification.passed


def test_box_unknown_name_message() -> None:
    with pytest.raises(UnknownOptionError, match=r"unknown signal in box 'zz'; valid: x1, x2, u, a, b, a_d1, b_d1"):
        derive_flatness(_two_disturbances(), box={"zz": (0.0, 1.0)})


def test_box_bad_bounds_message() -> None:
    with pytest.raises(ConfigurationError, match=r"box\['x1'\]: expected finite bounds with low < high"):
        derive_flatness(_two_disturbances(), box={"x1": (1.0, 0.0)})


def test_n_samples_message() -> None:
    with pytest.raises(ConfigurationError, match=r"n_samples must be a positive integer or None \(the default count\), "
                       r"received 0"):
        derive_flatness(_two_disturbances(), n_samples=0)


def test_not_a_flat_system_message() -> None:
    with pytest.raises(ConfigurationError, match=r"expected a flatmpc\.FlatSystem, received str"):
        derive_flatness("quarter_car")  # type: ignore[arg-type]


def test_output_never_reached_by_the_input_message() -> None:
    x1, x2, u = (ca.SX.sym(n) for n in ("x1", "x2", "u"))
    sys_ = FlatSystem(name="unreach", states=[x1, x2], inputs=[u], dynamics=[-x1, u], flat_output=[x1],
                      output_names=["y"])
    with pytest.raises(NotFlatError, match="output 'y' never depends on the input within nx = 2 derivatives") as info:
        derive_flatness(sys_)
    assert info.value.relative_degrees == (-1,)


def test_mimo_relative_degree_sum_message() -> None:
    x1, x2, x3, u1, u2 = (ca.SX.sym(n) for n in ("x1", "x2", "x3", "u1", "u2"))
    sys_ = FlatSystem(name="short", states=[x1, x2, x3], inputs=[u1, u2], dynamics=[u1, u2, x1],
                      flat_output=[x1, x2], output_names=["ya", "yb"])
    with pytest.raises(NotFlatError, match=r"'ya' has relative degree 1, output 'yb' has relative degree 1.*"
                                           r"sum of relative degrees 2 != nx = 3"):
        derive_flatness(sys_)


def test_structurally_singular_decoupling_message() -> None:
    x1, x2, u1, u2 = (ca.SX.sym(n) for n in ("x1", "x2", "u1", "u2"))
    sys_ = FlatSystem(name="ssing", states=[x1, x2], inputs=[u1, u2], dynamics=[u1, x1 * u1],
                      flat_output=[x1, x2])
    with pytest.raises(NotFlatError, match=r"structurally singular \(structural rank 1 < nu = 2\)"):
        derive_flatness(sys_)


def test_numerically_singular_decoupling_message() -> None:
    x1, x2, u1, u2 = (ca.SX.sym(n) for n in ("x1", "x2", "u1", "u2"))
    sys_ = FlatSystem(name="nsing", states=[x1, x2], inputs=[u1, u2], dynamics=[u1 + u2, 2 * u1 + 2 * u2],
                      flat_output=[x1, x2])
    with pytest.raises(NotFlatError, match=r"singular at all 16 samples: numerical rank at most 1 < nu = 2, "
                                           r"condition numbers"):
        derive_flatness(sys_, n_samples=16)


def test_generated_derivative_name_clash_message() -> None:
    x1, x2, u, a, clash = (ca.SX.sym(n) for n in ("x1", "x2", "u", "a", "a_d1"))
    sys_ = FlatSystem(name="clash", states=[x1, x2], inputs=[u], disturbances=[a],
                      parameters=[Parameter(clash, 1.0)], dynamics=[x2 + a, clash * u], flat_output=[x1])
    with pytest.raises(NameClashError, match=r"derivative 'a_d1' .* is already used by a symbol of 'clash'"):
        derive_flatness(sys_)


def test_newton_failure_in_linearize_state_map_message() -> None:
    """y = sin(x1) cannot reach z1 = 2: the nonlinear inverse fails with a FlatnessDomainError, not silently."""
    x1, x2, u = (ca.SX.sym(n) for n in ("x1", "x2", "u"))
    sys_ = FlatSystem(name="sine_out", states=[x1, x2], inputs=[u], dynamics=[x2, u], flat_output=[ca.sin(x1)])
    maps = derive_flatness(sys_)
    assert maps.state_map_kind == "nonlinear" and maps.verification.passed
    with pytest.raises(FlatnessDomainError, match=r"from_flat found no solution at z = \[2.0, 0.0\].*check the point"):
        maps.linearize_state_map([2.0, 0.0], [])

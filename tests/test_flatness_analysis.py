"""flatmpc.flatness.analysis: linearizability, the Brunovsky flat output, candidates, dynamic extension.

The systems are in ``tests/analysis_systems.py``; each one's own flat output is a poor guess so
that the analysis has to find the flat output.
"""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
from analysis_systems import LINEAR, planar_quadrotor, suspension_deflections, unicycle_like

from flatmpc.errors import ConfigurationError, DimensionError, NameClashError, UnknownOptionError
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.analysis import analyze
from flatmpc.flatness.extension import extend_system
from flatmpc.system import FlatSystem, Signal


def _flat_by_matrices(A: np.ndarray, B: np.ndarray, C: np.ndarray, indices: tuple[int, ...]) -> None:
    """y = C x has relative degrees ``indices`` and an invertible decoupling matrix (checked on A, B)."""
    rows = []
    for i, k in enumerate(indices):
        for j in range(k - 1):
            coef = C[i] @ np.linalg.matrix_power(A, j) @ B
            size = np.abs(C[i]) @ np.abs(np.linalg.matrix_power(A, j)) @ np.abs(B)
            assert np.all(np.abs(coef) <= 1e-9 * np.maximum(size, 1e-300)), (i, j, coef)
        rows.append(C[i] @ np.linalg.matrix_power(A, k - 1) @ B)
    D = np.array(rows)
    assert np.linalg.cond(D) < 1e8, D


@pytest.mark.parametrize("name", sorted(LINEAR))
def test_linear_system_flat_output(name: str) -> None:
    build, indices = LINEAR[name]
    system = build()
    a = analyze(system, derive_check=False)
    assert a.linear.exact and a.linear.controllable
    assert a.linear.indices == indices
    assert sum(indices) == system.nx
    _flat_by_matrices(a.linear.A, a.linear.B, a.linear.coefficients, indices)
    assert a.linear_check is not None and a.linear_check.flat
    assert a.linear_check.relative_degrees == indices
    assert not a.candidate.flat  # the system's own output is a poor guess
    assert a.linearizable and a.accessibility.accessible
    out = a.suggested_output
    assert out is not None and out.shape == (system.nu, 1)
    assert a.verdict().startswith("flat, but")
    for i in range(system.nu):  # the largest coefficient is 1 and the text names the states
        assert np.max(np.abs(a.linear.coefficients[i])) == pytest.approx(1.0)
        assert any(n in a.linear.text[i] for n in system.state_names)


@pytest.mark.parametrize("name", sorted(LINEAR))
def test_linear_flat_output_derives(name: str) -> None:
    build, indices = LINEAR[name]
    system = build()
    a = analyze(system, derive_check=False)
    out = a.suggested_output
    maps = derive_flatness(system.with_flat_output([out[i] for i in range(system.nu)]))
    assert maps.relative_degrees == indices and sum(maps.relative_degrees) == system.nx
    assert maps.verification.decoupling_rank_min == system.nu
    assert maps.verification.passed, maps.verification.message


def test_linear_output_text_round_trips() -> None:
    """The exact text, parsed back as an output, gives the same analysis (it is usable as --output)."""
    system = suspension_deflections()
    a = analyze(system, derive_check=False)
    b = analyze(system, output=list(a.linear.exact_text), derive_check=False)
    assert b.candidate.flat and b.candidate.relative_degrees == (4,)


def test_normalizations_match_the_momentum_output() -> None:
    """ms*zs + mu*zu = ms*s + (ms + mu)*t in the deflection coordinates (s, t, vs, vu)."""
    system = suspension_deflections()
    ms, mu = 300.0, 40.0
    big = analyze(system, derive_check=False, normalization="max").linear.coefficients[0]
    first = analyze(system, derive_check=False, normalization="first").linear.coefficients[0]
    np.testing.assert_allclose(big, [ms / (ms + mu), 1.0, 0.0, 0.0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(first, [1.0, (ms + mu) / ms, 0.0, 0.0], rtol=1e-9, atol=1e-12)


def test_not_static_feedback_linearizable_and_its_extension() -> None:
    system = unicycle_like()
    a = analyze(system)
    assert a.accessibility.accessible and a.accessibility.rank_min == 3
    lz = a.linearizability
    assert not lz.linearizable and lz.failure is not None
    assert lz.failure.kind == "involutivity" and lz.failure.k == 1
    assert {lz.failure.a, lz.failure.b} == {"g_u1", "g_u2"}
    assert lz.failure.fraction == 1.0 and set(lz.failure.point) == {"x1", "x2", "x3"}
    assert "not static feedback linearizable" in a.summary()
    c = a.candidate
    assert c.relative_degrees == (1, 1) and not c.flat and c.zero_columns == ("u2",)
    assert c.extension is not None and c.extension.extension == {"u1": 1}
    assert c.extension.relative_degrees == (2, 2) and c.extension.n_states == 4 and c.extension.flat
    assert c.extension.derivation is not None and c.extension.derivation.passed
    assert a.suggested_extension == {"u1": 1}


def test_quarter_car_zu_is_not_a_flat_output(loaded_model) -> None:
    system = loaded_model("quarter_car").system
    zu = system.x[system.state_names.index("zu")]
    a = analyze(system, output=[zu])
    c = a.candidate
    assert c.relative_degrees == (2,) and not c.flat and c.extension is None
    assert "not a flat output" in c.message and "zero dynamics" in c.message
    assert c.derivation is not None and not c.derivation.derived
    assert a.linearizable  # the system is static feedback linearizable ...
    assert a.linear_check is not None and a.linear_check.flat and a.linear_check.relative_degrees == (4,)
    p = dict(zip(system.parameter_names, system.p_default, strict=True))
    coeffs = a.linear.coefficients[0]  # ... through the momentum-weighted position zs + (mu/ms) zu
    np.testing.assert_allclose(coeffs[[0, 2]], [1.0, p["mu"] / p["ms"]], rtol=1e-9)
    assert coeffs[1] == 0.0 and coeffs[3] == 0.0
    assert "L = zu is not a flat output" in a.verdict()
    assert "zs + 0.133103*zu" in a.summary()


def test_quarter_car_own_output_is_flat(loaded_model) -> None:
    a = analyze(loaded_model("quarter_car").system)
    assert a.candidate.flat and a.candidate.relative_degrees == (4,)
    assert a.candidate.derivation is not None and a.candidate.derivation.passed
    assert a.verdict().startswith("flat: the output (L)")
    assert [d.rank_min for d in a.linearizability.distributions] == [1, 2, 3, 4]


@pytest.mark.slow  # over 4 s: the default run stays within its 3 minutes
def test_planar_quadrotor_through_its_dynamic_extension() -> None:
    system = planar_quadrotor()
    a = analyze(system)
    assert not a.linearizable and a.linearizability.failure.kind == "involutivity"
    assert a.linearizability.failure.k == 2
    assert a.accessibility.accessible
    c = a.candidate
    assert c.relative_degrees == (2, 2) and c.decoupling_rank_max == 1 and c.zero_columns == ("a",)
    ext = c.extension
    assert ext is not None and ext.extension == {"T": 2} and ext.found and ext.flat
    assert ext.relative_degrees == (4, 4) and ext.n_states == 8
    assert len(ext.steps) == 2 and ext.derivation is not None and ext.derivation.passed
    assert a.suggested_extension == {"T": 2}
    maps = derive_flatness(system, dynamic_extension=a.suggested_extension)
    assert maps.relative_degrees == (4, 4) and maps.system.nx == 8 and maps.verification.passed


def test_mpc_df_runs_on_the_extended_quadrotor() -> None:
    from flatmpc.controllers.base import StepStatus
    from flatmpc.controllers.mpc_df import make_mpc_df
    from flatmpc.references import Setpoint
    from flatmpc.scenario import CostWeights, Scenario
    from flatmpc.simulation import simulate

    ext = extend_system(planar_quadrotor(), {"T": 2})
    maps = derive_flatness(ext)
    sc = Scenario(cost=CostWeights(Q={"x": 10.0, "y": 10.0, "vx": 1.0, "vy": 1.0, "th": 1.0, "w": 0.1}, R=1e-2),
                  Ts=0.02, Np=20, duration=5.0, reference=Setpoint({"px": 0.0, "py": 0.0}))
    ctrl = make_mpc_df(ext, maps, sc, terminal_cost="dare")
    x0 = ext.state_vector({"x": 0.3, "y": -0.2, "T": 9.81})  # hovering, displaced
    r = simulate(ext, ctrl, None, sc.duration, sc.Ts, x0=x0)
    assert np.all(r.status == StepStatus.OK) and not ctrl.events
    ix, iy = ext.state_names.index("x"), ext.state_names.index("y")
    assert abs(r.x[-1, ix]) < 0.02 * 0.3 and abs(r.x[-1, iy]) < 0.02 * 0.2
    assert r.x[-1, ext.state_names.index("T")] == pytest.approx(9.81, abs=0.05)  # back to hover thrust


def test_extend_system_states_units_ranges() -> None:
    base = planar_quadrotor()
    ext = extend_system(base, {"T": 3})
    assert ext.state_names == (*base.state_names, "T", "T_dot", "T_ddot")
    assert ext.input_names == ("T_dot3", "a")
    units = {s.name: s.unit for s in (*ext.states, *ext.inputs)}
    assert (units["T"], units["T_dot"], units["T_ddot"], units["T_dot3"]) == ("m/s^2", "m/s^3", "m/s^4", "m/s^5")
    assert all(s.range == (6.0, 14.0) for s in ext.states[-3:]) and ext.inputs[0].range == (6.0, 14.0)
    f = ca.Function("f", [ext.x, ext.u, ext.p], [ext.f_expr])
    xdot = np.asarray(f(np.arange(1.0, 10.0), [7.0, 0.5], ext.p_default)).ravel()
    assert list(xdot[-3:]) == [8.0, 9.0, 7.0]  # T' = T_dot, T_dot' = T_ddot, T_ddot' = T_dot3
    assert ext.parameter_names == base.parameter_names and ext.output_names == base.output_names
    assert extend_system(base, {"T": 0}) is base


def test_extend_system_errors() -> None:
    base = planar_quadrotor()
    with pytest.raises(UnknownOptionError, match="unknown input to prolong 'x'"):
        extend_system(base, {"x": 1})
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ConfigurationError, match="integer >= 0"):
            extend_system(base, {"T": bad})
    u, w = ca.SX.sym("u"), ca.SX.sym("u_dot")
    clash = FlatSystem("clash", [Signal(w)], [u], [u], [w])
    with pytest.raises(NameClashError, match="'u_dot'"):
        extend_system(clash, {"u": 1})


def test_not_control_affine_is_analysed_through_its_affine_extension() -> None:
    x, v, u = (ca.SX.sym(n) for n in ("x", "v", "u"))
    system = FlatSystem("cubic_drive", [x, v], [u], [v, u + 0.1 * u**3], [v])
    a = analyze(system)
    assert not a.control_affine and a.linearizability.linearizable
    assert a.accessibility.n == 3  # (x, v, u)
    assert "not affine in u" in a.summary()
    assert a.linear_check is not None and a.linear_check.flat and a.linear.text == ("x",)


def test_uncontrollable_system_has_no_flat_output() -> None:
    x1, x2, u = (ca.SX.sym(n) for n in ("x1", "x2", "u"))
    system = FlatSystem("uncontrollable", [x1, x2], [u], [u, -x2], [x1])
    a = analyze(system)
    assert a.accessibility.rank_max == 1 and not a.accessibility.accessible
    assert not a.linearizable and a.linearizability.failure.kind == "rank_deficient"
    assert not a.linear.controllable and a.linear.flat_output is None and "not controllable" in a.linear.message
    assert a.suggested_output is None and a.verdict().startswith("not static feedback linearizable")


def test_output_text_and_validation(loaded_model) -> None:
    system = loaded_model("quarter_car").system
    a = analyze(system, output="ms*zs + mu*zu", derive_check=False)
    assert a.candidate.flat and a.candidate.output_text == (str(system.y_expr[0]),)
    with pytest.raises(UnknownOptionError, match="does not depend on the inputs"):
        analyze(system, output="zs + FA")
    with pytest.raises(ConfigurationError, match="not allowed"):
        analyze(system, output="__import__('os')")
    with pytest.raises(DimensionError, match="one expression per input"):
        analyze(system, output=["zs", "zu"])
    with pytest.raises(UnknownOptionError, match="normalization"):
        analyze(system, normalization="sum")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="rtol"):
        analyze(system, rtol=0.5)
    with pytest.raises(UnknownOptionError, match="signal in box"):
        analyze(system, box={"nope": (0.0, 1.0)})


def test_deterministic_and_json() -> None:
    system = planar_quadrotor()
    a, b = (analyze(system, seed=3, n_samples=32, derive_check=False) for _ in range(2))
    assert a.linearizability.failure.point == b.linearizability.failure.point
    doc = json.loads(json.dumps(a.to_dict(), allow_nan=False))
    assert doc["suggested_extension"] == {"T": 2} and doc["linearizable"] is False
    assert doc["candidate"]["extension"]["relative_degrees"] == [4, 4]
    assert doc["linear"]["controllability_indices"] == [2, 4] and doc["n_samples"] == 32


def test_singular_decoupling_in_the_box_is_reported() -> None:
    """With a thrust range through 0 the extension's decoupling matrix (det = -T) is singular in the box."""
    ext = extend_system(planar_quadrotor(thrust_range=(-4.0, 14.0)), {"T": 2})
    a = analyze(ext)
    c = a.candidate
    assert c.relative_degrees == (4, 4) and c.extension is None
    assert c.derivation is not None and c.derivation.derived and not c.derivation.passed
    assert "singular" in c.derivation.message


def test_lower_index_output_is_freed_of_the_higher_ones_pivots() -> None:
    """(x1 + m2/(m1 + m2) s, x3), not x3 plus a multiple of the first output."""
    a = analyze(LINEAR["stroke_chain"][0](), derive_check=False)
    assert a.linear.text == ("x1 + 0.25*s", "x3")


def test_equal_indices_are_recombined_to_positions() -> None:
    """A puck pushed by two thrusters at +-45 degrees: the flat output is (x, y), not two momenta."""
    x, vx, y, vy, F1, F2 = (ca.SX.sym(n) for n in ("x", "vx", "y", "vy", "F1", "F2"))
    m, c = 2.0, 0.7071067811865476
    system = FlatSystem("puck", [x, vx, y, vy], [F1, F2], [vx, c * (F1 + F2) / m, vy, c * (F1 - F2) / m], [vx, vy])
    a = analyze(system)
    assert a.linear.indices == (2, 2) and a.linear.text == ("x", "y")
    assert a.linear_check is not None and a.linear_check.flat


def test_dependent_inputs_and_an_unreachable_output() -> None:
    x1, x2, u1, u2 = (ca.SX.sym(n) for n in ("x1", "x2", "u1", "u2"))
    twin = FlatSystem("twin_motors", [x1, x2], [u1, u2], [x2, u1 + u2], [x1, x2])  # two motors on one shaft
    a = analyze(twin, derive_check=False)
    assert a.linear.indices == (2, 0) and a.linear.flat_output is None
    assert "input(s) u2 depend on the others" in a.verdict()
    ext = a.candidate.extension
    assert ext is not None and not ext.found and "every input appears" in ext.message
    x, v, u = (ca.SX.sym(n) for n in ("x", "v", "u"))
    drift = FlatSystem("drift", [x, v], [u], [u, -v], [v])  # v is not reached by u
    c = analyze(drift, derive_check=False).candidate
    assert c.relative_degrees == (-1,) and "never depend on the inputs" in c.message and not c.flat

"""Inverses at the edges of their box and next to a domain boundary.

A root on an end of a scalar block's box (the sampled point itself, on the box's face) has a
residual that rounds to either sign there; where it rounds to the other end's sign and the
widened bracket leaves the domain (a sqrt of a negative level), the solve found no bracket and
the verification failed. A coupled block's Newton overshoots a root next to a domain boundary
from the box's centre, and a residual NaN in one entry passed the convergence test. The systems:
the trial's twin tanks (``tests/natural_models/twin_tanks.py``) and small residuals of our own.
Last, the verification's failure message: the samples' count, a point between them, its digits.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.flatness import derive_flatness
from flatmpc.flatness.inverse import solve_equations
from flatmpc.model_loader import load_model

TWIN = Path(__file__).with_name("natural_models") / "twin_tanks.py"


def _twin():
    system = load_model(str(TWIN)).system
    return system, derive_flatness(system)


def test_twin_tanks_derivation_passes_verification() -> None:
    maps = _twin()[1]
    ver = maps.verification
    assert ver.passed, ver.message
    assert ver.worst_point is None and ver.failed_fraction == 0.0
    assert ver.round_trip_state < 1e-12 and ver.round_trip_input < 1e-12
    assert maps.state_map_explicit and "scalar Newton h1" in maps.state_map_note


def test_twin_tanks_inverse_on_the_faces_of_its_box() -> None:
    """The point the verification failed at, then points with coordinates on the box's faces."""
    system, maps = _twin()
    p = np.asarray(system.p_default, dtype=float)
    x = np.array([0.02, 1.5, 1.0, 0.05162032818381916])  # h1 at its range's low end
    z = np.asarray(maps.to_flat(x, np.zeros(0), p), dtype=float).reshape(-1)
    np.testing.assert_allclose(np.asarray(maps.from_flat(z, np.zeros(0), p), dtype=float).reshape(-1), x,
                               rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(maps.evaluate_state(z), x, rtol=1e-13, atol=1e-15)
    _, S, _ = maps.linearize_state_map(z, [])  # the implicit function's derivatives there: (dz/dx)^-1
    J = ca.Function("J", [system.x, system.p], [ca.jacobian(maps.z_expr, system.x)])
    np.testing.assert_allclose(S, np.linalg.inv(np.asarray(J(x, p), dtype=float)), rtol=1e-10, atol=1e-12)
    lo = np.array([s.range[0] for s in system.states])
    hi = np.array([s.range[1] for s in system.states])
    rng = np.random.default_rng(3)
    n = 2000
    X = lo[:, None] + (hi - lo)[:, None] * rng.random((4, n))
    face = rng.random((4, n)) < 0.5  # each coordinate on its low or high face half of the time
    X = np.where(face, np.where(rng.random((4, n)) < 0.5, lo[:, None], hi[:, None]), X)
    P = np.tile(p[:, None], (1, n))
    Z = np.asarray(maps.to_flat.map(n)(X, np.zeros((0, n)), P), dtype=float)
    X_rt = np.asarray(maps.from_flat.map(n)(Z, np.zeros((0, n)), P), dtype=float)
    np.testing.assert_allclose(X_rt, X, rtol=1e-12, atol=1e-14)


def test_a_scalar_root_on_the_box_edge_rounding_to_the_wrong_side() -> None:
    """sqrt(h) = z with z one ulp below sqrt(lo): g(lo) > 0 like g(hi), and below lo sqrt has no value
    (the widened bracket starts at lo - width < 0). The root, a few ulps below lo, is found."""
    h, z = ca.SX.sym("h"), ca.SX.sym("z")
    lo, hi = 0.02, 1.5
    inv = solve_equations(ca.sqrt(h) - z, h, [z], ["z"], np.array([lo]), np.array([hi]), np.array([0.76]),
                          "edge", "h")
    assert inv.explicit
    for zv in (np.nextafter(np.sqrt(lo), 0.0), np.sqrt(lo), np.nextafter(np.sqrt(hi), 2.0)):
        np.testing.assert_allclose(float(inv.function(zv)), zv**2, rtol=1e-14)
    # the upper end next to its domain boundary: sqrt(2 - h) = z, h at hi = 1.98 to rounding
    inv2 = solve_equations(ca.sqrt(2.0 - h) - z, h, [z], ["z"], np.array([0.0]), np.array([1.98]),
                           np.array([0.99]), "edge_hi", "h")
    for zv in (np.nextafter(np.sqrt(0.02), 1.0), np.nextafter(np.sqrt(0.02), 0.0)):
        np.testing.assert_allclose(float(inv2.function(zv)), 2.0 - zv**2, rtol=1e-14)
    assert np.isnan(float(inv.function(-1.0)))  # no root at all: NaN, not the box's end


def test_a_coupled_block_next_to_a_domain_boundary_returns_the_root_or_nan_never_another_point() -> None:
    """Each level feeds both equations (not tearable: a Newton homotopy). From the box's centre Newton
    overshoots roots near w0 = 0 to w0 < 0, where the first residual is NaN and the second small: that
    passed as converged (a negative level). The retries from seeds near the low corner find them."""
    w, z = ca.SX.sym("w", 2), ca.SX.sym("z", 2)
    F = 0.01 * ca.vertcat(0.7 * ca.sqrt(w[0]) + 0.3 * ca.sqrt(w[1]) * w[0],
                          0.7 * ca.sqrt(w[1]) + 0.3 * ca.sqrt(w[0]) * w[1])
    inv = solve_equations(F - z, w, [z], ["z"], np.zeros(2), 1.5 * np.ones(2), 0.75 * np.ones(2), "cross", "w")
    assert any(b.startswith("Newton homotopy") for b in inv.blocks)
    rng = np.random.default_rng(0)
    n = 300
    W = np.vstack([10.0 ** rng.uniform(-4, np.log10(1.5), n), rng.uniform(0.0, 1.5, n)])
    Z = np.asarray(ca.Function("f", [w], [F]).map(n)(W), dtype=float)
    W_rt = np.asarray(inv.function.map(n)(Z), dtype=float)
    np.testing.assert_allclose(W_rt, W, rtol=1e-9, atol=1e-12)
    assert np.all(np.isnan(np.asarray(inv.function([-1.0, 0.0]), dtype=float)))  # no solution: NaN


def test_twin_tanks_levels_below_the_box_down_to_the_domain_boundary() -> None:
    """h1 below its range's low end 0.02 (a plan leaving the box): widening the bracket by one width
    would end at h1 < 0 where sqrt has no value; it stops at the boundary instead."""
    system, maps = _twin()
    p = np.asarray(system.p_default, dtype=float)
    for h1 in (0.019, 0.01, 1e-3, 1e-4):
        x = np.array([h1, 0.02 * h1 / 0.019, 0.5, 0.3])  # both headers below their boxes
        z = np.asarray(maps.to_flat(x, np.zeros(0), p), dtype=float).reshape(-1)
        np.testing.assert_allclose(maps.evaluate_state(z), x, rtol=1e-12)
    ver = derive_flatness(system, box={"h1": (-0.3, 1.5)}).verification  # past the boundary: its h1 < 0 fail
    assert not ver.passed and abs(ver.failed_fraction - 0.3 / 1.8) < 0.02
    assert f"{round(ver.failed_fraction * ver.n_samples)} of {ver.n_samples} samples" in ver.message


def test_the_failure_message_counts_the_samples_and_names_a_point_between_them() -> None:
    from flatmpc.flatness.verify import _failure_message

    point = {"h1": 0.02, "h4": 0.05162032818381916}
    between = _failure_message("from_flat", "no solution", point, float("inf"), 1e-8, 0, 1024, True)
    assert between.startswith("from_flat fails on 0 of 1024 samples (0 %) and at a point between them")
    assert "no finite round trip" in between and "inf" not in between
    assert "h4 = 0.05162032818381916" in between  # every digit: the point reproduces the failure
    sampled = _failure_message("from_flat", "another branch", point, 0.25, 1e-8, 15, 1024, False)
    assert sampled.startswith("from_flat fails on 15 of 1024 samples (1.46 %); worst: relative round-trip error 0.25")

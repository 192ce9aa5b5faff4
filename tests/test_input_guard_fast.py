"""InputGuard's decoupling check through a FastFunction with the |det B| / ||B||_F^(nu-1) screen.

Own test systems (not bundled):

* ``arm2``: two inputs, flat outputs (x1, x3), decoupling matrix (a disturbance d scales one entry)
  ``B = [[1 + x1^2, x3], [0.3, 1 - 0.5 sin(x1) + 0.2 d]]``, singular where
  ``x3 = (1 + x1^2)(1 - 0.5 sin(x1) + 0.2 d) / 0.3`` (x3 ~ 3.1 and above for small d), outside the
  verification box x3 in -2..2 but reached by the test points;
* ``gain1``: one input with the gain cos(x1) (singular at x1 = pi/2);
* ``chain5``: five inputs (no screening, SVD on every call), ``B = I + 0.4 diag(sin x) + 0.3 x1 E``
  with E the ones above the diagonal.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from flatmpc.compiled import codegen
from flatmpc.controllers.base import ControllerEvent
from flatmpc.controllers.limits_support import SCREEN_MAX_NU, InputGuard
from flatmpc.errors import SingularityError, UnknownOptionError
from flatmpc.flatness import FlatnessMaps, derive_flatness
from flatmpc.system import FlatSystem, Parameter, Signal

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(autouse=True)
def _no_env_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)


def arm2() -> FlatSystem:
    x1, x2, x3, x4 = (ca.SX.sym(n) for n in ("x1", "x2", "x3", "x4"))
    u1, u2, d, k = ca.SX.sym("u1"), ca.SX.sym("u2"), ca.SX.sym("d"), ca.SX.sym("k")
    return FlatSystem(
        name="arm2",
        states=[Signal(x1, "rad", range=(-1.0, 1.0)), Signal(x2, "rad/s", range=(-2.0, 2.0)),
                Signal(x3, "m", range=(-2.0, 2.0)), Signal(x4, "m/s", range=(-2.0, 2.0))],
        inputs=[Signal(u1, "N", range=(-3.0, 3.0)), Signal(u2, "N", range=(-3.0, 3.0))],
        disturbances=[Signal(d, "1", range=(-0.5, 0.5))],
        parameters=[Parameter(k, 0.7, "1/s^2")],
        dynamics=[x2, -k * ca.sin(x1) + (1 + x1**2) * u1 + x3 * u2,
                  x4, -k * x3 + 0.3 * u1 + (1 - 0.5 * ca.sin(x1) + 0.2 * d) * u2],
        flat_output=[x1, x3],
        output_names=["y1", "y2"],
    )


def gain1() -> FlatSystem:
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    return FlatSystem(
        name="gain1",
        states=[Signal(x1, "rad", range=(-0.2, 1.2)), Signal(x2, "rad/s", range=(-2.0, 2.0))],
        inputs=[Signal(u, "N m", range=(-3.0, 3.0))],
        dynamics=[x2, -ca.sin(x1) + ca.cos(x1) * u],
        flat_output=[x1],
        output_names=["y"],
    )


def chain5() -> FlatSystem:
    n = SCREEN_MAX_NU + 1
    x = [ca.SX.sym(f"x{i + 1}") for i in range(n)]
    u = [ca.SX.sym(f"u{i + 1}") for i in range(n)]
    B = ca.SX.eye(n) + 0.4 * ca.diag(ca.vertcat(*[ca.sin(xi) for xi in x]))
    for i in range(n):
        for j in range(i + 1, n):
            B[i, j] = B[i, j] + 0.3 * x[0]
    f = B @ ca.vertcat(*u)
    return FlatSystem(
        name="chain5",
        states=[Signal(xi, "m", range=(-1.0, 1.0)) for xi in x],
        inputs=[Signal(ui, "m/s", range=(-1.0, 1.0)) for ui in u],
        dynamics=[f[i] for i in range(n)],
        flat_output=x,
    )


@pytest.fixture(scope="module")
def arm2_maps() -> tuple[FlatSystem, FlatnessMaps]:
    system = arm2()
    return system, derive_flatness(system)


def exact(maps: FlatnessMaps, p: np.ndarray, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> float:
    """The reference measure: the decoupling Function called with numpy arguments, then numpy's SVD."""
    B = np.asarray(maps.decoupling(x, u, dbar[: maps.n_dbar], p), dtype=float)  # type: ignore[misc]
    if B.size == 1:
        return abs(float(B.reshape(-1)[0]))
    return float(np.linalg.svd(B, compute_uv=False)[-1]) if np.all(np.isfinite(B)) else 0.0


def arm2_points(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Random points, half of them at relative distances 1e-12 .. 1e-1 from the singular set in x3."""
    pts = []
    for i in range(n):
        x = rng.uniform([-1.0, -2.0, -2.0, -2.0], [1.0, 2.0, 2.0, 2.0])
        d = rng.uniform(-0.5, 0.5, size=1)
        if i % 2:
            x3s = (1 + x[0] ** 2) * (1 - 0.5 * math.sin(x[0]) + 0.2 * d[0]) / 0.3
            x[2] = x3s * (1 + rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-12, -1))
        pts.append((x, rng.uniform(-3, 3, size=2), d))
    return pts


@pytest.mark.parametrize("mode", ["buffer", pytest.param("compiled", marks=needs_cc)])
def test_fast_check_agrees_with_the_exact_svd_measure(arm2_maps, mode):
    system, maps = arm2_maps
    assert maps.verification.decoupling_varies and maps.n_dbar == 1
    guard = InputGuard(system, maps, None, None, "t", fast_mode=mode)
    assert guard.fast_mode == mode
    tol = guard._tol
    rng = np.random.default_rng(20261215)
    n_singular = 0
    for x, u, d in arm2_points(rng, 400):
        ref = exact(maps, system.p_default, x, u, d)
        assert guard.measure(x, u, d) == pytest.approx(ref, rel=1e-10, abs=1e-14)
        bound = guard.screen(x, u, d)
        assert bound <= ref * (1 + 1e-9) + 1e-14, (x, bound, ref)  # a lower bound of sigma_min
        assert guard.singular(x, u, d) == (not ref > tol), (x, ref, tol)
        n_singular += not ref > tol
    assert 0 < n_singular < 200  # the points reach the singular set, and most are regular


def test_regular_points_need_no_svd(arm2_maps, monkeypatch):
    system, maps = arm2_maps
    guard = InputGuard(system, maps, None, None, "t")
    calls = []
    svd = np.linalg.svd
    monkeypatch.setattr(np.linalg, "svd", lambda *a, **k: calls.append(1) or svd(*a, **k))
    rng = np.random.default_rng(7)
    for _ in range(100):  # inside the verification box, away from the singular set (x3 ~ 3.1)
        x = rng.uniform([-1.0, -2.0, -1.0, -2.0], [1.0, 2.0, 1.0, 2.0])
        assert not guard.singular(x, rng.uniform(-3, 3, size=2), rng.uniform(-0.5, 0.5, size=1))
    assert calls == []
    x_sing = np.array([0.0, 0.0, 1.0 / 0.3, 0.0])  # det = 0 at x1 = 0, d = 0
    assert guard.singular(x_sing, np.zeros(2), np.zeros(1))
    assert calls  # the exact SVD decides near the singular set


@needs_cc
def test_buffer_and_compiled_modes_agree(arm2_maps):
    system, maps = arm2_maps
    gb = InputGuard(system, maps, None, None, "t", fast_mode="buffer")
    gc_ = InputGuard(system, maps, None, None, "t", fast_mode="compiled")
    assert (gb.fast_mode, gc_.fast_mode) == ("buffer", "compiled")
    for x, u, d in arm2_points(np.random.default_rng(3), 100):
        assert gc_.screen(x, u, d) == pytest.approx(gb.screen(x, u, d), rel=1e-12, abs=1e-15)
        assert gc_.measure(x, u, d) == pytest.approx(gb.measure(x, u, d), rel=1e-12, abs=1e-15)
        assert gc_.singular(x, u, d) == gb.singular(x, u, d)


def test_singular_point_raises_and_logs_as_before(arm2_maps):
    system, maps = arm2_maps
    guard = InputGuard(system, maps, None, None, "arm2-guard")
    x, u, d = np.array([0.0, 0.1, 1.0 / 0.3, 0.0]), np.array([0.5, -0.2]), np.zeros(1)
    assert guard.measure(x, u, d) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(SingularityError, match="arm2-guard") as e:
        guard.require_regular(x, u, d)
    assert e.value.point["x3"] == pytest.approx(1.0 / 0.3)
    guard.require_regular(np.array([0.0, 0.1, 0.5, 0.0]), u, d)  # regular: no error
    events: list[ControllerEvent] = []
    if guard.singular(x, u, d):
        guard.event_singular(events, 4, 0.08, x)
    assert guard.n_singular == 1 and [ev.kind for ev in events] == ["singular"]
    # a non-finite decoupling matrix is singular (measure 0)
    x_nan = np.array([float("nan"), 0.0, 0.0, 0.0])
    assert guard.singular(x_nan, u, d) and guard.measure(x_nan, u, d) == 0.0


def test_one_input_screen_is_the_measure():
    system = gain1()
    maps = derive_flatness(system)
    guard = InputGuard(system, maps, None, None, "t")
    for x1 in np.linspace(-0.2, 2.0, 57):
        x = np.array([x1, 0.3])
        ref = exact(maps, system.p_default, x, np.zeros(1), np.zeros(0))
        assert guard.screen(x, np.zeros(1), np.zeros(0)) == guard.measure(x, np.zeros(1), np.zeros(0))
        assert guard.measure(x, np.zeros(1), np.zeros(0)) == pytest.approx(ref, rel=1e-12, abs=1e-15)
        assert guard.singular(x, np.zeros(1), np.zeros(0)) == (not ref > guard._tol)
    assert guard.singular(np.array([math.pi / 2, 0.0]), np.zeros(1), np.zeros(0))
    assert guard.singular(np.array([float("inf"), 0.0]), np.zeros(1), np.zeros(0))  # not finite


def test_many_inputs_skip_the_screen():
    system = chain5()
    maps = derive_flatness(system)
    assert maps.verification.decoupling_varies and system.nu > SCREEN_MAX_NU
    guard = InputGuard(system, maps, None, None, "t", fast_mode="buffer")
    rng = np.random.default_rng(11)
    for _ in range(50):
        x = rng.uniform(-1.0, 1.0, size=system.nu)
        u = np.zeros(system.nu)
        ref = exact(maps, system.p_default, x, u, np.zeros(0))
        assert guard.screen(x, u, np.zeros(0)) == guard.measure(x, u, np.zeros(0))  # no bound: exact
        assert guard.measure(x, u, np.zeros(0)) == pytest.approx(ref, rel=1e-10, abs=1e-14)
        assert guard.singular(x, u, np.zeros(0)) == (not ref > guard._tol)


def test_constant_decoupling_and_no_maps_have_no_check():
    system = arm2()
    guard = InputGuard(system, None, None, None, "t")
    assert guard.fast_mode is None and guard._check is None
    assert not guard.singular(np.zeros(4), np.zeros(2), np.zeros(1))
    assert guard.measure(np.zeros(4), np.zeros(2), np.zeros(1)) == math.inf


def test_unknown_fast_mode_is_an_error(arm2_maps):
    system, maps = arm2_maps
    with pytest.raises(UnknownOptionError, match="fastest"):
        InputGuard(system, maps, None, None, "t", fast_mode="fastest")  # type: ignore[arg-type]

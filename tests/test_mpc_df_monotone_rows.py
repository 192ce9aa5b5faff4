"""Exact actuator rows for an input map monotone in one affine combination (controllers/mpc_df/monotone_rows.py).

Map layer: the structure found on systems of our own (an equal-percentage valve's logarithm, a resistor heater's
square root, a diode heater's Newton inverse of P = V Is (exp(V / V0) - 1)), the rows' limits mapped back through
the input map onto the input limits, and the structure refused where the input map is not of that form (a valve
whose heat flow is s Kv (Tw - Ts), the quarter car's and the half car's maps). Closed loop: the valve tanks and
the heater on the linear path, against NMPC-IPOPT, and the C step against the Python step.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc.bench.cost import run_cost
from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.monotone_rows import monotone_rows
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent
ROWS = HERE / "models_rows"
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


def _rows(exp: Experiment) -> object:
    c = exp.make_controller("mpc-df", engine="python")
    return c, monotone_rows(exp.maps, c.p, c.u_min, c.u_max, c._x_lo, c._x_hi, c.Np)


@pytest.mark.parametrize("path", [ROWS / "valve_tanks.py", ROWS / "joule_block.py",
                                  HERE / "natural_models" / "diode_plate.py"], ids=lambda p: p.stem)
def test_the_rows_limits_are_the_input_limits_through_the_map(path: Path) -> None:
    """At a point of the box with ell just inside its lower and its upper limit (1e-12 of the row's width), the input
    map gives the input's limits (to 1e-5 of their span: the heater's square root turns 1e-12 into 1e-6)."""
    exp = Experiment.from_model(str(path))
    c, mr = _rows(exp)
    assert mr is not None and np.all(np.isfinite(mr.lo)) and np.all(mr.lo < mr.hi)
    maps, rng = exp.maps, np.random.default_rng(3)
    for _ in range(5):
        x = c._x_lo + (c._x_hi - c._x_lo) * rng.uniform(0.1, 0.9, c.nx)
        d = np.zeros(maps.n_dbar)
        inward = 1e-12 * (mr.hi - mr.lo)
        for ell, u_lim in ((mr.lo + inward, c.u_min), (mr.hi - inward, c.u_max)):
            v = np.linalg.solve(mr.c_v, ell - mr.c_x @ x - mr.c_d @ d)
            u = np.asarray(maps.input_map(x, v, d, c.p), dtype=float).reshape(-1)
            assert np.allclose(u, u_lim, rtol=0, atol=1e-5 * (c.u_max - c.u_min)), (u, u_lim)
    assert "exact row" in mr.describe(exp.system.input_names, maps.v_names)


def test_the_rows_combination_is_affine_and_its_jacobians_constant() -> None:
    exp = Experiment.from_model(str(ROWS / "valve_tanks.py"))
    c, mr = _rows(exp)
    X = np.random.default_rng(0).uniform(0.5, 2.0, (c.nx, c.Np))
    V = np.random.default_rng(1).normal(size=(c.nu, c.Np))
    U, Jx, Jv = (np.asarray(o) for o in mr.function(X, V, np.zeros((0, c.Np)), c.p))
    np.testing.assert_allclose(U, mr.c_x @ X + mr.c_v @ V, rtol=1e-14)
    np.testing.assert_array_equal(Jx, np.tile(mr.c_x, (1, c.Np)))
    np.testing.assert_array_equal(Jv, np.tile(mr.c_v, (1, c.Np)))


def test_a_bilinear_valve_law_is_not_taken_for_the_structure() -> None:
    """s = P / (Kv (Tw - Ts)): the slab temperature enters beside the affine heat demand P."""
    _, mr = _rows(Experiment.from_model(str(ROWS / "hydronic_room.py")))
    assert mr is None


@pytest.mark.parametrize(("model", "scenario"), [("quarter_car", "highway_bump"), ("half_car", None)])
def test_the_bundled_cars_input_maps_are_not_taken_for_it(model: str, scenario: str | None) -> None:
    exp = Experiment.from_model(model, scenario=scenario)
    c = exp.make_controller("mpc-df", engine="python")
    assert c.force_limits and c.monotone_rows is None


def test_a_bounded_box_is_needed_for_a_verdict() -> None:
    """The samples are drawn in the maps' box: a one-dimensional heater's square root is found in a bounded one,
    and an unbounded box gives no verdict (the tangent rows stay)."""
    from flatmpc import FlatSystem, Signal
    from flatmpc.flatness import derive_flatness

    T, V = ca.SX.sym("T"), ca.SX.sym("V")
    sys_ = FlatSystem(name="root_heater", states=[Signal(T, "K", "temperature", (250.0, 300.0))],
                      inputs=[Signal(V, "V", "voltage", (0.0, 30.0), limits=(0.0, 24.0))],
                      dynamics=[(V**2 / 10.0 - 2.0 * (T - 280.0)) / 100.0], flat_output=[T], output_names=["temp"])
    maps = derive_flatness(sys_)
    assert monotone_rows(maps, np.zeros(0), np.array([0.0]), np.array([24.0]), np.array([250.0]),
                         np.array([300.0]), 5) is not None
    assert monotone_rows(maps, np.zeros(0), np.array([0.0]), np.array([24.0]), np.array([-np.inf]),
                         np.array([300.0]), 5) is None


def test_the_valve_tanks_linear_path_equals_nmpc() -> None:
    """The rows exact on the valve's flow: one QP per step and NMPC-IPOPT's closed-loop cost (decision u) to 1e-8
    (measured 8e-11); the tangent rows had J 97453 against 34484."""
    exp = Experiment.from_model(str(ROWS / "valve_tanks.py"))
    c = exp.make_controller("mpc-df", engine="python")
    assert c.linear and c.monotone_rows is not None and c.rows.layout.exact
    r = exp.run(c)
    J = run_cost(exp, r)
    assert c.n_qp == r.n_steps and not [e for e in r.events if e.kind != "unverified_maps"]
    J_nmpc = run_cost(exp, exp.run(exp.make_controller("nmpc-ipopt", decision="u")))
    assert abs(J / J_nmpc - 1.0) < 1e-8, (J, J_nmpc)


def test_the_heater_from_its_singular_start_equals_nmpc() -> None:
    """V = sqrt(R P) from V = 0: the row's lower limit moved inward from the singular V = 0 to where the guard takes
    the map as regular; the closed loop's cost equals NMPC-IPOPT's to 1e-6 (measured 2e-9; tangent rows: 3.2
    times it, 139 events)."""
    exp = Experiment.from_model(str(ROWS / "joule_block.py"))
    c = exp.make_controller("mpc-df", engine="python")
    assert c.monotone_rows is not None
    r = exp.run(c)
    assert abs(r.x[-1, 1] - 340.0) < 0.5
    J, J_nmpc = run_cost(exp, r), run_cost(exp, exp.run("nmpc-ipopt"))
    assert abs(J / J_nmpc - 1.0) < 1e-6, (J, J_nmpc)
    assert not [e for e in r.events if e.kind in ("singular", "fallback")]


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # two C libraries' first compile
@pytest.mark.parametrize("path", [ROWS / "valve_tanks.py", ROWS / "joule_block.py", ROWS / "valve_pair.py"],
                         ids=lambda p: p.stem)
def test_the_c_step_takes_the_same_rows(path: Path) -> None:
    """The C step with rows (its alpha the rows' combination, its limits the rows'), fed the Python step's states."""
    from flatmpc.export.replay import record, record_steps

    exp = Experiment.from_model(str(path))
    cp = exp.make_controller("mpc-df", engine="python")
    rec, _ = record(exp, cp, plan=True)
    cc = exp.make_controller("mpc-df", engine="c")
    assert cc.monotone_rows is not None
    t = np.arange(rec.n_steps) * exp.scenario.Ts
    rc = record_steps(cc, t, rec.x, rec.dbar, rec.preview, plan=True)
    assert float(np.max(np.abs(rc.u - rec.u))) <= 1e-8 * max(1.0, float(np.max(np.abs(rec.u))))


def test_two_valves_mimo_rows_exact_and_nmpcs_cost() -> None:
    """Two coupled tanks, each with its own equal-percentage valve (tests/models_rows/valve_pair.py): both inputs'
    rows exact, each valve on both of its limits, one QP per step, NMPC-IPOPT's closed-loop cost (decision u) to
    1e-8 (measured 3e-10; tangent rows: 38 % above it, 475 QPs, 53 events)."""
    exp = Experiment.from_model(str(ROWS / "valve_pair.py"))
    c = exp.make_controller("mpc-df", engine="python")
    mr = c.monotone_rows
    assert mr is not None and mr.c_v.shape == (2, 2) and np.count_nonzero(mr.c_v - np.diag(np.diag(mr.c_v))) == 0
    r = exp.run(c)
    u = np.asarray(r.u)
    for j in range(2):
        assert np.sum(np.isclose(u[:, j], 1.0)) >= 10 and np.sum(np.isclose(u[:, j], 0.0)) >= 1, j
    assert c.n_qp == r.n_steps and not r.events
    J, J_nmpc = run_cost(exp, r), run_cost(exp, exp.run(exp.make_controller("nmpc-ipopt", decision="u")))
    assert abs(J / J_nmpc - 1.0) < 1e-8, (J, J_nmpc)

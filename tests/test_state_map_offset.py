"""A linear state map with a constant offset, x = S z + Dr dbar + x0: MPC-DF's linear path and its C step.

A linear plant written in kelvin with the outdoor temperature a parameter has a constant term in its
dynamics, so its flat coordinates are z = M x + z0 (tests/models_rows/wall_room.py: a room heated through
its slab, z = (Tr, Tr'), z0 = (0, Ga Ta / Cr)). The derivation calls that map linear with the offset
x0 = -S z0 (``maps.state_map_offset``), and MPC-DF runs it on its linear path (precomputed matrices, the C
step with rows) instead of re-linearizing an exact map every step; its cost on x keeps the offset's linear
term where no reference cancels it. Checked here: the offset against the parameters and from_flat; the
regulation to x = 0 without a reference (a spring whose flat output is measured from an offset mark); the
linear path's closed loop against the nonlinear path's on the same maps (an exact map: the same controller to
the QP's precision, the slab's soft limit binding); the C step against the Python step, for a
constant within-sample feedback (wall_room) and for one re-discretized along the plan (hydronic_room.py:
a hot-water valve, the input map depends on the slab temperature), where the yardstick is the Python
step against itself with its measured states perturbed by 1e-15 relative (the kelvin states' rounding).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.experiment import Experiment
from flatmpc.export.replay import record, record_steps
from flatmpc.flatness import derive_flatness
from flatmpc.flatness.summary import render_summary
from flatmpc.simulation import SimulationOptions, simulate

HERE = Path(__file__).parent
ROOM = str(HERE / "models_rows" / "wall_room.py")
HYDRONIC = str(HERE / "models_rows" / "hydronic_room.py")
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(scope="module")
def room() -> Experiment:
    return Experiment.from_model(ROOM)


def test_the_offset_is_the_ambient_heat_flow_at_the_parameters(room: Experiment) -> None:
    maps, system = room.maps, room.system
    assert maps.state_map_kind == "linear" and "x0 = -S g(0, p) = [-110, 0]" in maps.state_map_note
    p = system.p_default.copy()
    names = [par.name for par in system.parameters]
    Ga, Gsr, Ta = (p[names.index(n)] for n in ("Ga", "Gsr", "Ta"))
    np.testing.assert_allclose(maps.state_map_offset(), [-Ga * Ta / Gsr, 0.0], rtol=1e-14)  # Ts at Tr = 0, Tr' = 0
    p[names.index("Ta")] = 260.0
    np.testing.assert_allclose(maps.state_map_offset(p), [-Ga * 260.0 / Gsr, 0.0], rtol=1e-14)
    S, _ = maps.state_map_matrices(p)
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = rng.uniform([260.0, 260.0], [340.0, 320.0])
        z = np.asarray(maps.to_flat(x, np.zeros(0), p), dtype=float).reshape(-1)
        np.testing.assert_allclose(S @ z + maps.state_map_offset(p), x, rtol=1e-13)
        np.testing.assert_allclose(np.asarray(maps.from_flat(z, np.zeros(0), p), dtype=float).reshape(-1), x,
                                   rtol=1e-13)
    assert "x0 = [-110, 0]" in render_summary(maps)


def test_a_map_without_offset_is_unchanged() -> None:
    maps = derive_flatness(Experiment.from_model("quarter_car").system)
    assert maps.state_map_kind == "linear" and "x0" not in maps.state_map_note
    assert np.array_equal(maps.state_map_offset(), np.zeros(maps.nz))


def _offset_spring() -> FlatSystem:
    """A mass on a spring whose flat output is its position from a mark 0.3 m off (z = 0 is x1 = 0.3 m)."""
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    return FlatSystem(
        name="offset_spring", states=[Signal(x1, "m", range=(-2, 2)), Signal(x2, "m/s", range=(-3, 3))],
        inputs=[Signal(u, "N", range=(-20, 20))], parameters=[Parameter(ca.SX.sym("k"), 2.0, "N/m")],
        dynamics=[x2, -2.0 * x1 + u], flat_output=[x1 - 0.3], output_names=["Y"])


@pytest.mark.parametrize("engine", ["python", pytest.param("auto", marks=[needs_cc, pytest.mark.compiled])])
def test_without_a_reference_the_cost_on_x_regulates_x_to_zero(engine: str) -> None:
    """The cost x'Qx with x = S z + x0 keeps a linear term in z (the offset's): the linear path regulates x to 0 as
    the nonlinear path and NMPC do (z to z0 = (-0.3, 0)), with the v box binding on the way."""
    system = _offset_spring()
    maps = derive_flatness(system)
    assert maps.state_map_kind == "linear"
    np.testing.assert_allclose(maps.state_map_offset(), [0.3, 0.0], atol=1e-15)
    opts = MPCDFOptions(Ts=0.02, Np=10, Q={"x1": 40.0, "x2": 1.0}, R=1e-3, v_min=-6.0, v_max=6.0, engine=engine)
    cl = MPCDFController(system, maps, opts)
    cn = MPCDFController(system, dataclasses.replace(maps, state_map_kind="affine", linear_state_map=None),
                         dataclasses.replace(opts, engine="python"))
    assert cl.linear and not cn.linear and (engine == "python" or cl.engine == "c")
    np.testing.assert_allclose(cl.ocp.cost_offset, [0.3, 0.0], atol=1e-15)
    sim = SimulationOptions(maps=maps)
    rl, rn = (simulate(system, c, None, 2.0, 0.02, x0=np.array([1.2, 0.0]), options=sim) for c in (cl, cn))
    assert np.max(np.abs(rl.u - rn.u)) <= 1e-8 * np.max(np.abs(rn.u))
    assert abs(rl.x[-1, 0]) < 0.02 and np.mean(np.isclose(np.abs(rl.v[:, 0]), 6.0)) >= 0.05


def test_the_linear_path_is_the_nonlinear_paths_controller(room: Experiment) -> None:
    """The same exact map through both paths: the heater binds at 1.5 kW, the slab at its soft
    limit 298.5 K (the offset moves that row's limits on the linear path); the loops agree to the QP's
    precision."""
    cl = room.make_controller("mpc-df", engine="python")
    rl = room.run(cl)
    as_nonlinear = dataclasses.replace(room.maps, state_map_kind="affine", linear_state_map=None)
    cn = dataclasses.replace(room, maps=as_nonlinear).make_controller("mpc-df", engine="python")
    rn = room.run(cn)
    assert cl.linear and not cn.linear and cl.n_state_rows == cn.n_state_rows == 20
    assert np.sum(np.isclose(rl.u, 1500.0)) >= 5
    assert np.max(np.abs(rl.u - rn.u)) <= 2e-6 * 1500.0
    assert np.max(np.abs(rl.x - rn.x)) <= 1e-6
    assert abs(rl.x[-1, 1] - 292.0) <= 0.3 and 298.49 <= np.max(rl.x[:, 0]) <= 298.51


def _replays(exp: Experiment, opts: dict) -> tuple[np.ndarray, np.ndarray, object]:
    """The C step's and the perturbed Python step's distance to the Python step on the Python closed loop's
    states (per step, max over u of |du| / (1 + |u|)), and the C controller."""
    cp = exp.make_controller("mpc-df", engine="python", **opts)
    cc = exp.make_controller("mpc-df", engine="auto", **opts)
    assert cc.engine == "c", cc.engine_reason
    rec, _ = record(exp, cp, plan=True)
    t = np.arange(rec.n_steps) * exp.scenario.Ts
    rc = record_steps(cc, t, rec.x, rec.dbar, rec.preview)
    rs = record_steps(exp.make_controller("mpc-df", engine="python", **opts), t, rec.x * (1.0 + 1e-15), rec.dbar,
                      rec.preview)
    scale = 1.0 + np.abs(rec.u)
    return (np.max(np.abs(rc.u - rec.u) / scale, axis=1), np.max(np.abs(rs.u - rec.u) / scale, axis=1), cc)


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow
def test_the_fixed_hold_c_step_with_the_offset_equals_the_python_step(room: Experiment) -> None:
    """A linear plant: the C step with rows at its constructed hold; the offset moves the slab's row limits."""
    du, spread, cc = _replays(room, {})
    assert cc._engine.rows and cc._engine.k.fixed_hold
    assert np.max(du) <= max(1e-9, 2.0 * np.max(spread)), (np.max(du), np.max(spread))
    first = int(np.argmax(spread > 1e-9)) if np.any(spread > 1e-9) else len(spread)
    assert first > 100 and np.max(du[:first]) <= 1e-9, (first, np.max(du[:first]))


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # about 8 s: its own compile and three runs
def test_the_c_step_re_discretizing_along_the_plan_keeps_the_offset() -> None:
    """The hot-water valve: the within-sample feedback moves with the slab temperature, so the stage starts
    along the plan, x_i = S (z_i - z0) + Dr dbar_i, set the hold (re-discretized on about 70 steps).

    Measured on the Python loop's states: the C step and the Python step agree to 1e-16 for 79 steps; from
    there, with the slab on its soft limit, the Python step with its states perturbed by 1e-15 relative moves u
    by up to 2.6e-6 and the C step by 3.0e-6 (the same plant in deviation coordinates: 2.5e-7), a property of
    the QP at 300 K which the offset does not change: without S (z_i - z0) in the C step the stage starts are
    110 K off and u differs by the valve's whole range from the first step."""
    exp = Experiment.from_model(HYDRONIC)
    du, spread, cc = _replays(exp, {})
    assert cc._engine.rows and not cc._engine.k.fixed_hold and cc.n_hold_updates >= 30
    first = int(np.argmax(spread > 1e-9)) if np.any(spread > 1e-9) else len(spread)
    assert first > 50 and np.max(du[:first]) <= 1e-9, (first, np.max(du[:first]))
    assert np.max(du) <= max(1e-9, 4.0 * np.max(spread)), (np.max(du), np.max(spread))


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow  # two exports' compiles, about 20 s
@pytest.mark.parametrize("model", [ROOM, HYDRONIC])
def test_the_export_replays_the_python_step_with_the_offset(model: str, tmp_path: Path) -> None:
    """``flatmpc export`` writes the same kernel: the replay against the Python recording within the documented
    tolerance (the conditioning bound, or twice the Python step's own spread where that is larger: the valve),
    the exported C test harness passing with it."""
    from flatmpc.cgen.render_rows import plan_tolerance, rows_tolerance
    from flatmpc.export import build_program, compare_rows, export_mpc_df, load_library, run_program

    exp = Experiment.from_model(model, command="export")
    c = exp.make_controller("mpc-df", engine="python", solver="daqp")
    res = export_mpc_df(c, tmp_path / "out", experiment=exp)
    d = res.data
    assert d.sizes["fixed_hold"] == int(model == ROOM) and np.all(d.condense["xc"] == 0.0)  # a reference: no x0
    np.testing.assert_allclose(d.fields["z0"], c.z_offset)
    lib = load_library(res)
    cmp = compare_rows(lib, res.recording)
    lib.close()
    tol, why = rows_tolerance(d)
    tol_plan, _ = plan_tolerance(d)
    assert cmp.max_rel_u <= float(tol) and cmp.max_rel_plan <= float(tol_plan), (cmp.max_rel_u, cmp.max_rel_plan, why)
    assert cmp.n_status_mismatches == 0 and int(cmp.solves.sum()) == c.n_qp
    if model == HYDRONIC:
        assert "spread" in why and float(tol) < 1e-4  # the measured floor, far below the valve's range
    code, out = run_program(build_program(res.out_dir, d.tag, "test"), str(res.files["replay"]), tol, tol_plan)
    assert code == 0 and "PASS" in out, out

"""MPC-DF's step as one C call (``engine="c"``, :mod:`flatmpc.controllers.mpc_df.c_engine`).

Oracle: the Python step of the same controller with the same backend (``engine="python"``,
``solver="boxqp"``: the same box-QP C through its adapter), in closed loop on systems of our own,
none bundled:

* ``offset_drag``: a linear state map with an offset (the flat output is x1 - 0.3, so the cost on x regulates
  the flat coordinates to z = (-0.3, 0), away from z = 0) and a cubic drag in the input map;
* ``bent_chain``: a nonlinear state map (z2 = x2 + 0.5 x1^2), relinearized every step in C;
* ``skew_pair``: two inputs through a state-dependent decoupling matrix (the run-time decoupling
  screen comes with u from the C call).

The v box binds on a large share of the steps (asserted), so the C box QP is exercised; the
closed loops must agree to rounding (1e-9 relative on u). Faults: a NaN state, a QP cut off at
one iteration, a missing compiler. Skipped without a C compiler (the reason is printed).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from flatmpc import FlatSystem, Parameter, Signal
from flatmpc.controllers.base import StepStatus
from flatmpc.controllers.mpc_df import MPCDFController, MPCDFOptions
from flatmpc.controllers.mpc_df.c_engine import BOXQP_MAX_NU
from flatmpc.errors import ConfigurationError, SolverUnavailableError
from flatmpc.export import compiler_or_reason
from flatmpc.flatness import derive_flatness
from flatmpc.references import Setpoint
from flatmpc.simulation import SimulationOptions, simulate

pytestmark = [
    pytest.mark.skipif(compiler_or_reason()[0] is None, reason=compiler_or_reason()[1] or "no compiler"),
    pytest.mark.compiled,
]

TS = 0.02


def _offset_drag() -> FlatSystem:
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    k, c = ca.SX.sym("k"), ca.SX.sym("c")
    return FlatSystem(
        name="offset_drag",
        states=[Signal(x1, "m", range=(-2, 2)), Signal(x2, "m/s", range=(-3, 3))],
        inputs=[Signal(u, "N", range=(-20, 20))],
        parameters=[Parameter(k, 2.0, "N/m"), Parameter(c, 0.4, "N s^3/m^3")],
        dynamics=[x2, -k * x1 - c * x2**3 + u],
        flat_output=[x1 - 0.3],
        output_names=["Y"],
    )


def _bent_chain() -> FlatSystem:
    x1, x2, u = ca.SX.sym("x1"), ca.SX.sym("x2"), ca.SX.sym("u")
    return FlatSystem(
        name="bent_chain",
        states=[Signal(x1, "m", range=(-1.5, 1.5)), Signal(x2, "m/s", range=(-3, 3))],
        inputs=[Signal(u, "N", range=(-30, 30))],
        parameters=[],
        dynamics=[x2 + 0.5 * x1**2, u],
        flat_output=[x1],
        output_names=["Y"],
    )


def _skew_pair() -> FlatSystem:
    px, vx, py, vy = (ca.SX.sym(n) for n in ("px", "vx", "py", "vy"))
    f1, f2, m = ca.SX.sym("f1"), ca.SX.sym("f2"), ca.SX.sym("m")
    return FlatSystem(
        name="skew_pair",
        states=[Signal(px, "m", range=(-1.5, 1.5)), Signal(vx, "m/s", range=(-2, 2)),
                Signal(py, "m", range=(-1.5, 1.5)), Signal(vy, "m/s", range=(-2, 2))],
        inputs=[Signal(f1, "N", range=(-10, 10)), Signal(f2, "N", range=(-10, 10))],
        parameters=[Parameter(m, 0.8, "kg")],
        dynamics=[vx, (f1 + 0.4 * ca.tanh(py) * f2 - 0.3 * vx**3) / m, vy, (f2 - 0.3 * ca.sin(px) * f1) / m],
        flat_output=[px, py],
        output_names=["X", "Y"],
    )


CASES = {
    # system, x0, Q, v bound (binding), kind of state map
    "offset_drag": (_offset_drag, [1.2, 0.0], {"x1": 40.0, "x2": 1.0}, 6.0, "linear"),
    "bent_chain": (_bent_chain, [1.0, -0.5], {"x1": 40.0, "x2": 1.0}, 5.0, "nonlinear"),
    "skew_pair": (_skew_pair, [1.0, 0.0, -0.8, 0.0], {"px": 40.0, "py": 40.0, "vx": 1.0, "vy": 1.0}, 4.0, "linear"),
}
_MAPS: dict[str, tuple] = {}


def _setup(name: str):
    if name not in _MAPS:
        make, *_ = CASES[name]
        system = make()
        _MAPS[name] = (system, derive_flatness(system))
    return _MAPS[name]


def _controller(name: str, Np: int = 5, **kw) -> MPCDFController:
    system, maps = _setup(name)
    _, _, Q, vb, _ = CASES[name]
    opts = MPCDFOptions(Ts=TS, Np=Np, Q=Q, **{"R": 1e-3, "v_min": -vb, "v_max": vb, **kw})
    return MPCDFController(system, maps, opts)


def _run(ctrl: MPCDFController, name: str, duration: float = 1.5, **sim):
    system, maps = _setup(name)
    return simulate(system, ctrl, None, duration, TS, x0=np.array(CASES[name][1], dtype=float),
                    options=SimulationOptions(keep_going_on_divergence=True, maps=maps, **sim))


@pytest.mark.parametrize("Np", [5, pytest.param(20, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", sorted(CASES))
def test_c_step_equals_the_python_step_in_closed_loop(name: str, Np: int) -> None:
    c = _controller(name, Np, engine="c")
    p = _controller(name, Np, engine="python", solver="boxqp")
    assert c.engine == "c" and p.engine == "python" and c.solver_name == p.solver_name == "boxqp"
    assert c.maps.state_map_kind == CASES[name][4]
    rc, rp = _run(c, name), _run(p, name)
    scale = max(1.0, float(np.max(np.abs(rp.u))))
    assert np.max(np.abs(rc.u - rp.u)) <= 1e-9 * scale, name
    assert np.all(np.isfinite(rc.u)) and not c.events and c.n_fallbacks == 0
    if c.linear:  # the same steps skip the QP (the unconstrained minimizer is inside the box)
        assert (c.n_qp, c.n_unconstrained) == (p.n_qp, p.n_unconstrained)
    else:  # the C step's nonlinear path solves the QP at every step (the same solution)
        assert c.n_qp == len(rc.u) and p.n_qp + p.n_unconstrained == len(rp.u)
    # the box binds on a large share of the steps (the QP ran, the plan at a bound)
    at_bound = np.isclose(np.abs(rc.v[:, 0]), CASES[name][3], rtol=1e-9)
    assert at_bound.mean() >= 0.1, f"{name}: the v box bound on only {at_bound.mean():.0%} of the steps"
    # and the closed loop regulates the states (offset_drag's flat coordinates to z = (-0.3, 0), not 0)
    assert abs(rc.x[-1, 0]) < 0.05


def test_reset_reproduces_a_fresh_c_step_bitwise() -> None:
    c = _controller("bent_chain", 8, engine="c")
    r1 = _run(c, "bent_chain", 0.6)
    c.reset()
    assert c.n_qp == 0 and not c.events and np.array_equal(c.ws.plan, np.zeros(c.NU))
    r2 = _run(c, "bent_chain", 0.6)
    fresh = _run(_controller("bent_chain", 8, engine="c"), "bent_chain", 0.6)
    assert np.array_equal(r1.u, r2.u) and np.array_equal(r1.u, fresh.u)


def test_controllers_of_one_structure_share_the_library_not_the_data() -> None:
    a = _controller("offset_drag", engine="c")
    b = _controller("offset_drag", engine="c", R=1.0)  # other numbers, same structure
    assert a._engine.library == b._engine.library
    x, d, pv = np.array([0.9, 0.2]), np.zeros(0), np.zeros((0, 0))
    ua, ub = a.step(0.0, x, d, pv).copy(), b.step(0.0, x, d, pv).copy()
    pa = _controller("offset_drag", engine="python", solver="boxqp").step(0.0, x, d, pv)
    pb = _controller("offset_drag", engine="python", solver="boxqp", R=1.0).step(0.0, x, d, pv)
    np.testing.assert_allclose(ua, pa, rtol=1e-12)
    np.testing.assert_allclose(ub, pb, rtol=1e-12)
    assert abs(ua[0] - ub[0]) > 1e-3 * abs(ua[0])  # the weights differ, so do the inputs


def test_inner_loop_hold_reads_v_from_the_c_plan() -> None:
    c = _controller("skew_pair", engine="c")
    p = _controller("skew_pair", engine="python", solver="boxqp")
    rc, rp = _run(c, "skew_pair", 0.8, input_hold="inner_loop"), _run(p, "skew_pair", 0.8, input_hold="inner_loop")
    np.testing.assert_allclose(rc.x, rp.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rc.v, rp.v, rtol=0, atol=1e-9 * float(np.max(np.abs(rp.v))))


def test_a_nan_state_falls_back_with_a_finite_input_and_an_event() -> None:
    c = _controller("bent_chain", engine="c")
    u0 = c.step(0.0, np.array([0.5, 0.1]), np.zeros(0), np.zeros((0, 0))).copy()
    u = c.step(TS, np.array([np.nan, 0.1]), np.zeros(0), np.zeros((0, 0)))
    assert np.all(np.isfinite(u)) and c.last_status == StepStatus.FALLBACK
    kinds = [e.kind for e in c.events]
    assert kinds and kinds[-1] in ("fallback", "nonfinite_u"), kinds
    assert np.all(np.abs(c.ws.plan) <= 5.0 + 1e-12)  # the shifted plan, clipped to the v box
    assert np.all(np.isfinite(u0))


def test_a_qp_cut_off_falls_back_inside_the_box_and_names_the_status() -> None:
    c = _controller("offset_drag", engine="c", max_iter=1, unconstrained_fast_path=False)
    res = _run(c, "offset_drag", 0.5)
    assert c.n_fallbacks > 0 and np.all(np.isfinite(res.u))
    assert any("QP status MAX_ITER (boxqp" in e.message for e in c.events)
    assert np.all(np.abs(res.v) <= 6.0 + 1e-12)
    assert c.last_qp is not None


@pytest.mark.slow  # five controllers built: about 8 s
def test_what_the_c_step_does_not_run_keeps_the_python_step_and_says_why() -> None:
    lim = _controller("bent_chain", u_min=-4.0, u_max=4.0)  # rows on a nonlinear map: the C step with rows
    assert lim.engine == "c" and lim._engine.nonlinear and lim.solver_name == "daqp"
    at_state = _controller("bent_chain", u_min=-4.0, u_max=4.0, linearization="state")
    assert at_state.engine == "python" and "rows" in at_state.engine_reason
    ref = _controller("bent_chain", reference=Setpoint({"Y": 0.1}), u_min=-30.0, u_max=30.0)
    assert ref.engine == "c" and ref._engine.nonlinear
    other = _controller("offset_drag", solver="daqp")
    assert other.engine == "python" and "daqp" in other.engine_reason
    with pytest.raises(ConfigurationError, match=r"engine='c'.*rows"):
        _controller("bent_chain", engine="c", u_min=-30.0, u_max=30.0, linearization="state")
    big = _controller("offset_drag", Np=BOXQP_MAX_NU + 1)
    assert big.solver_name == "daqp"
    assert "engine 'c'" in _controller("offset_drag").describe()


def test_without_a_compiler_auto_runs_python_and_daqp(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))
    c = _controller("offset_drag")
    assert c.engine == "python" and c.solver_name == "daqp"
    res = _run(c, "offset_drag", 0.3)
    assert np.all(np.isfinite(res.u))
    with pytest.raises(ConfigurationError, match=r"engine='c'.*no C compiler"):
        _controller("offset_drag", engine="c")
    with pytest.raises(SolverUnavailableError, match=r"boxqp.*CC="):
        _controller("offset_drag", solver="boxqp")


@pytest.mark.parametrize("name", ["mpc-df", "mpc-df-preview"])
def test_c_step_reads_dbar_and_the_preview_as_the_python_step(loaded_model, name: str) -> None:
    """A model with a previewed disturbance (the quarter car's road: dbar has derivatives, and the
    preview model reads Np samples ahead): both engines give the same closed loop."""
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(loaded_model("quarter_car"), input_hold="zoh")
    c = exp.make_controller(name, v_min=(-4.5,), v_max=(4.5,))
    p = exp.make_controller(name, v_min=(-4.5,), v_max=(4.5,), engine="python")
    assert c.engine == "c" and p.engine == "python" and p.solver_name == "boxqp"
    rc, rp = exp.run(c), exp.run(p)
    assert c.n_qp > 0.3 * len(rc.u) and c.n_unconstrained > 0  # the box binds on many steps, not all
    np.testing.assert_allclose(rc.u, rp.u, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(rp.u))))


@pytest.mark.parametrize("kind", ["steps", "plan"])
@pytest.mark.parametrize("name", ["skew_pair", "bent_chain"])
def test_c_step_tracks_a_reference_as_the_python_step(name: str, kind: str) -> None:
    """A setpoint with steps and a planned rest-to-rest trajectory, on a linear state map (skew_pair:
    the reference terms are rewritten into the C step's g0s) and a nonlinear one (bent_chain: x_ref
    and v_ref over the horizon are per-step inputs of the C step)."""
    from flatmpc.references import plan_point_to_point

    _, maps = _setup(name)
    if name == "skew_pair":
        ref = (Setpoint({"X": [(0.0, 0.3), (0.4, -0.2)], "Y": 0.25}) if kind == "steps"
               else plan_point_to_point(maps, {"X": 1.0, "Y": -0.8}, {"X": 0.2, "Y": 0.4}, T=0.6, t0=0.1))
        target, cols = (-0.2, 0.25) if kind == "steps" else (0.2, 0.4), [0, 2]
    else:
        ref = (Setpoint({"Y": [(0.0, 0.4), (0.5, -0.3)]}) if kind == "steps"
               else plan_point_to_point(maps, {"Y": 1.0}, {"Y": 0.5}, T=0.6, t0=0.1))
        target, cols = ((-0.3,) if kind == "steps" else (0.5,)), [0]
    c = _controller(name, 8, reference=ref)
    p = _controller(name, 8, reference=ref, engine="python", solver="boxqp")
    assert c.engine == "c", c.engine_reason
    rc, rp = _run(c, name, 3.0), _run(p, name, 3.0)
    np.testing.assert_allclose(rc.u, rp.u, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(rp.u))))
    assert c.n_qp > 0
    np.testing.assert_allclose(rc.x[-1, cols], target, atol=0.03)  # tracked, not regulated to 0


@pytest.mark.slow
def test_a_controller_freed_by_the_gc_inside_a_library_load_does_not_deadlock(monkeypatch, tmp_path) -> None:
    """Regression (new-user test): the cyclic GC can run a bound evaluator's finalizer (which takes
    codegen's lock) while codegen._library holds that lock on the same thread. The controller here is
    put in a reference cycle on purpose, so only the GC frees it, at the library load of the next build."""
    import ctypes
    import gc
    import threading
    import weakref

    c = _controller("bent_chain", 7, engine="c")
    c._cycle = c  # only the cyclic GC frees it
    wr = weakref.ref(c)
    del c
    real = ctypes.PyDLL
    loads = []

    def pydll_with_gc(*a, **k):
        loads.append(a)
        gc.collect()  # what CPython may do at any allocation
        return real(*a, **k)

    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path))  # new shared objects: codegen must load them

    monkeypatch.setattr(ctypes, "PyDLL", pydll_with_gc)
    done = threading.Event()

    def build() -> None:
        _controller("skew_pair", 6, engine="python", fast_mode="compiled")  # loads shared objects
        done.set()

    th = threading.Thread(target=build, daemon=True)
    th.start()
    th.join(60)
    assert done.is_set(), "deadlock: the GC's finalizer waited on codegen's lock held by the same thread"
    assert loads and wr() is None


def test_copy_and_pickle_are_refused_with_the_fix() -> None:
    import copy
    import pickle

    c = _controller("offset_drag", engine="c")
    for f in (copy.copy, copy.deepcopy, pickle.dumps):
        with pytest.raises(ConfigurationError, match=r"cannot be pickled or copied.*MPCDFOptions"):
            f(c)


def test_a_nan_state_is_one_fallback_without_a_singularity_event() -> None:
    """The first cause (non-finite data) is what the event says, as on the Python step; the decoupling
    check is not run on a NaN state (the C already replaced u)."""
    for engine in ("c", "python"):
        c = _controller("skew_pair", engine=engine, solver="boxqp")
        c.step(0.0, np.array([0.5, 0.0, -0.3, 0.0]), np.zeros(0), np.zeros((0, 0)))
        u = c.step(TS, np.array([np.nan, 0.0, -0.3, 0.0]), np.zeros(0), np.zeros((0, 0)))
        assert np.all(np.isfinite(u)) and c.n_fallbacks == 1, engine
        kinds = [e.kind for e in c.events]
        assert kinds[0] == "fallback" and "non-finite" in c.events[0].message, (engine, kinds)
        assert "singular" not in kinds, (engine, kinds)

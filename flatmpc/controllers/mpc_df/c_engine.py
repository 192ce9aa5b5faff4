"""MPC-DF's whole step as one C call: the export's library, built with runtime data, through ctypes.

Call contract
-------------
``engine, reason = build_c_engine(controller)`` (constructor of
:class:`~flatmpc.controllers.mpc_df.MPCDFController`, ``engine="auto"`` or ``"c"``) returns a
:class:`CEngine` or ``(None, why not)``. Per step::

    engine.x[:] = x; engine.dbar[:] = dbar; engine.preview[:] = preview   # input buffers
    status = engine.call()          # 0 OK, 2 FALLBACK (the C <tag>_step, one ctypes call)
    engine.u, engine.plan           # views of the C output and plan [unit(u)], [unit(v)]
    engine.status                   # int32 view: status, qp_status (-1: no QP), qp_iterations,
                                    #   fallback_why (0, 1 QP failed, 2 non-finite data, 3 non-finite u)

``engine.reset()`` is ``<tag>_reset`` plus the constructed Hessian written back. In the controller,
``build_engine(ctrl)`` chooses the C step (or says why not) and ``engine_buffers(ctrl, engine)`` names the
workspace's buffers in its memory; ``step_c(ctrl, t, x, dbar, preview)`` (bound as the controller's
``_step_c``) is the step around the C call: the counters, the events, the fallback and the recovery of a
failed QP with rows (``finish_rows_step``), the applied input's checks.

What runs in C is exactly what ``flatmpc export`` writes (:mod:`flatmpc.export`: the same
extraction, templates and box-QP solver ``flatmpc_boxqp``), compiled as one translation unit with
*runtime data*: the constant matrices are fields of the C state filled from the controller's
arrays after ``<tag>_init`` (:func:`flatmpc.cgen.render.render_sources`), so the C depends on the
controller's structure (model, horizon, sparsity, options compiled in) and not on its numbers, and
one cached library serves every controller of that structure (:func:`flatmpc.compiled.codegen.
load_library`). Supported: the configurations the export supports (box bounds on v, no QP rows; linear state
maps, and nonlinear ones within the compiled-nonlinear size rule) with ``solver="boxqp"``, plus a
reference (linear map: its terms are the runtime data ``g0s``, rewritten from Python when the
reference moves, :mod:`.references`; nonlinear map: x_ref and v_ref over the horizon, per-step
inputs of the C step). QP rows (input limits, soft or hard state rows) take the C step with rows
instead: on a linear state map with the hold re-discretized along the plan, or with a constant
within-sample feedback (a linear plant: its constructed hold), :mod:`.c_engine_rows`
(``engine.rows`` is True; one ``step`` call per step, the re-discretization and the re-condensing
included, :mod:`flatmpc.cgen.condense`), on a nonlinear state map :mod:`.c_engine_nonlinear`
(``engine.nonlinear`` is True; the iterations along the plan in C). Anything else returns the reason
and the controller keeps its Python step.

Agreement with the Python step (``engine="python"``, ``solver="boxqp"``): the same closed loop to
rounding (tests/test_mpc_df_c_engine.py: 1e-9 relative on u, on systems of our own). Where it can
differ: a QP cut off by ``max_iter`` (far below what the QP needs) is a fallback on both, but the next
solve starts from the clipped unconstrained plan in C and from the cut-off iterate in the Python
adapter, so the loops part; and the C step's nonlinear path solves the QP at every step (the
Python step skips it when the unconstrained plan is inside the box: the same solution, other
``n_qp`` / ``n_unconstrained`` counts).

Per-call cost (measured 2026-12-15, quarter car, Np = 5, 2-vCPU Xeon @ 2.00 GHz): the ctypes call
with pre-converted ``c_void_p`` arguments 0.9 us including the C step; with ``argtypes`` set the
same call took 4.1 us, so none are set.
"""

from __future__ import annotations

import ctypes
import functools
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from flatmpc.controllers.base import StepStatus
from flatmpc.errors import ConfigurationError

if TYPE_CHECKING:
    from flatmpc.controllers.mpc_df.controller import MPCDFController

__all__ = ["BOXQP_MAX_NU", "CEngine", "auto_solver", "build_c_engine", "build_engine", "c_engine_unsupported",
           "c_fallback", "c_last_qp", "c_reference", "engine_buffers", "finish_rows_step", "step_c", "step_c_rows"]

_ORDER = ("config", "qp_header", "header", "qp", "casadi", "controller")
"""The export's texts in the order of one translation unit (headers before their users)."""


BOXQP_MAX_NU = 40
"""Largest number of QP variables (Np nu) for which ``solver="auto"`` takes ``"boxqp"`` (its dense
refactorization per active-set change costs O(n^3); DAQP's updates O(n^2)); see
``benchmarks/README.md`` (bench_qp_box) for the measurement behind it."""


def _no_compiled_code(controller: Any) -> str | None:
    """Why this controller may not run compiled C (no compiler, buffer mode), or None."""
    from flatmpc.compiled.codegen import find_compiler
    from flatmpc.compiled.fast import ENV_MODE, effective_mode

    mode = controller.options.fast_mode
    if effective_mode(mode) == "buffer":
        return ("fast_mode='buffer' (compiled code turned off)" if mode == "buffer"
                else f"{ENV_MODE}=buffer (compiled code turned off)")
    cc, why = find_compiler()
    return None if cc is not None else f"no C compiler ({why}; install gcc or set CC)"


def auto_solver(controller: Any) -> str:
    """The backend of ``solver="auto"``: ``"boxqp"`` for a box-only QP of at most
    :data:`BOXQP_MAX_NU` variables with a C compiler and compiled mode allowed, else
    :data:`flatmpc.qp.factory.DEFAULT_SOLVER`."""
    from flatmpc.qp.factory import DEFAULT_SOLVER

    c = controller
    if c.rows.A.shape[0] or c.force_limits or c.NU > BOXQP_MAX_NU or _no_compiled_code(c) is not None:
        return DEFAULT_SOLVER
    return "boxqp"


def c_engine_unsupported(controller: Any) -> str | None:
    """Why the C engine cannot run this controller's step, or None when it can."""
    from flatmpc.controllers.mpc_df.nonlinear_compiled import expanded_size_reason

    c, o = controller, controller.options
    if c.rows.A.shape[0] or c.force_limits:
        return "QP rows (input limits or state constraints): the C step solves box bounds on v only"
    if o.hold_update_tol is not None:
        return "hold_update_tol: the prediction is re-discretized by the Python step"
    why = _no_compiled_code(c)
    if why is not None:
        return why
    if c.solver_name != "boxqp":
        if o.solver == "auto" and c.NU > BOXQP_MAX_NU:
            return (f"{c.NU} QP variables (Np nu) > BOXQP_MAX_NU = {BOXQP_MAX_NU}: solver='auto' takes "
                    f"{c.solver_name!r} there, measured faster than the C step's box QP (solver='boxqp' forces it)")
        return f"solver {c.solver_name!r} (the C step solves with flatmpc's box QP: solver='boxqp')"
    if not c.linear:
        return expanded_size_reason(c.nx, c.NU, c.Np)
    if not c._fused:
        return "an input map that cannot be generated to C"
    return None


def _build_rows_engine(controller: Any) -> tuple[Any, str | None]:
    """The C step with rows, or ``(None, why not)``: :mod:`.c_engine_rows` for a linear state map,
    :mod:`.c_engine_nonlinear` for a nonlinear one."""
    if controller.linear:
        from flatmpc.controllers.mpc_df.c_engine_rows import RowsEngine as Engine
        from flatmpc.controllers.mpc_df.c_engine_rows import rows_step_unsupported as unsupported
    else:
        from flatmpc.controllers.mpc_df.c_engine_nonlinear import NonlinearEngine as Engine
        from flatmpc.controllers.mpc_df.c_engine_nonlinear import nonlinear_engine_unsupported as unsupported

    # the box-only step's reason (the rows themselves) says nothing here: the C step with rows is the one that applies
    why = _no_compiled_code(controller) or unsupported(controller)
    if why is not None:
        return None, f"the C step with QP rows (input limits, state constraints): {why}"
    try:
        return Engine(controller), None
    except ConfigurationError as e:
        return None, f"the C step with QP rows (input limits, state constraints): {e}"


class CEngine:
    """A loaded C step bound to its buffers (module docstring)."""

    rows = False
    nonlinear = False

    def __init__(self, lib: ctypes.CDLL, tag: str, data: Any, runtime: list[tuple[str, np.ndarray]]) -> None:
        fn = functools.partial(getattr, lib)
        self.tag, self.library = tag, lib._name
        fn(f"{tag}_sizeof").restype = ctypes.c_ulong
        size = int(fn(f"{tag}_sizeof")())
        self._state = np.zeros(size // 8 + 2)  # 8-byte aligned
        ptr = ctypes.c_void_p(self._state.ctypes.data)
        for name in ("data", "status_ptr", "last_v", "screen_ptr"):
            fn(f"{tag}_{name}").restype = ctypes.c_void_p
        fn(f"{tag}_init")(ptr)
        self._data_fn = functools.partial(fn(f"{tag}_data"), ptr)
        self.x = np.zeros(data.nx)
        self.dbar = np.zeros(max(data.n_dbar, 1))
        self.n_preview = data.Np * data.n_dbar if data.preview else 0
        self.preview = np.zeros(max(self.n_preview, 1))
        self.u = np.zeros(data.nu)
        args = [ctypes.c_void_p(a.ctypes.data) for a in (self.x, self.dbar, self.preview, self.u)]
        self.call = functools.partial(fn(f"{tag}_step"), ptr, *args)
        self._reset_fn = functools.partial(fn(f"{tag}_reset"), ptr)
        self._keep = (lib, ptr, args)
        self._names = [name for name, _ in runtime]
        self._data = [self._field(k, np.asarray(v).size) for k, (_, v) in enumerate(runtime)]
        for view, (_, v) in zip(self._data, runtime, strict=True):
            view[:] = np.asarray(v, dtype=float).reshape(-1)
        from flatmpc.cgen.render import RUNTIME_STATE_FIELDS  # the state fields <tag>_data reaches after the data

        sizes = {"Hs": data.NU**2, "S_H": data.nx**2, "gs": data.NU, "z": data.nx, "xref": data.Np * data.nx,
                 "vref": data.NU}
        state = {name: self._field(len(runtime) + i, sizes[name]) for i, name in enumerate(RUNTIME_STATE_FIELDS)}
        self._built = {"Hs": data.Hs.reshape(-1, order="F").copy(), "S_H": data.S_H.reshape(-1, order="F").copy()}
        self._Hs_flat, self._S_H = state["Hs"], state["S_H"]
        self.gs, self.z = state["gs"], state["z"]
        """The step's scaled linear term gs (NU,) and flat coordinates z (nx,), views of the C state."""
        self.xref, self.vref = state["xref"], state["vref"]
        """The nonlinear path's x_ref(k+1..k+Np) (Np nx,) and v_ref (NU,), written by the controller."""
        self.Hs = self._Hs_flat.reshape(data.NU, data.NU, order="F")
        """The scaled Hessian the C holds now (NU, NU), a view (moves with a nonlinear state map)."""
        self.reset()
        self.status = np.frombuffer((ctypes.c_int * 4).from_address(fn(f"{tag}_status_ptr")(ptr)), dtype=np.int32)
        self.plan = np.frombuffer((ctypes.c_double * data.NU).from_address(fn(f"{tag}_last_v")(ptr)))
        self.screens = np.frombuffer((ctypes.c_double * 2).from_address(fn(f"{tag}_screen_ptr")(ptr)))
        """The decoupling screens at the unconstrained and the QP input (linear maps with a varying decoupling)."""
        self.has_screen = bool(data.linear and "screen" in data.functions["step"].function.name_out())

    def field(self, name: str) -> np.ndarray:
        """The runtime data field ``name`` (e.g. ``"step_g0s"``), a writable view of the C state."""
        if name not in self._names:
            raise ConfigurationError(f"C engine {self.tag}: no runtime data field {name!r}; fields: {self._names}.")
        return self._data[self._names.index(name)]

    def _field(self, k: int, n: int) -> np.ndarray:
        addr = self._data_fn(k)
        if not addr:
            raise ConfigurationError(f"C engine {self.tag}: runtime data field {k} does not exist in the library; "
                                     "the cached library does not match the controller. Clear the flatmpc cache.")
        return np.frombuffer((ctypes.c_double * max(n, 1)).from_address(addr))[:n]

    def reset(self) -> None:
        """``<tag>_reset`` and the constructed Hessian and its S written back (a fresh engine's state)."""
        self._reset_fn()
        self._Hs_flat[:] = self._built["Hs"]
        self._S_H[:] = self._built["S_H"]


def build_c_engine(controller: Any) -> tuple[CEngine | None, str | None]:
    """The C engine of a controller, or ``(None, reason)`` (module docstring)."""
    from flatmpc.cgen.render import render_sources
    from flatmpc.compiled.codegen import load_library, one_translation_unit
    from flatmpc.controllers.mpc_df.extraction import extract

    why = c_engine_unsupported(controller)
    if why is not None:
        return None, why
    try:
        data = extract(controller, sparse_constants=False)
        texts, runtime = render_sources(data, runtime_data=True)
    except ConfigurationError as e:
        return None, str(e)
    lib, why = load_library(one_translation_unit(*(texts[role] for role in _ORDER)),
                            f"the C step of {controller.name} ({data.tag})")
    if lib is None:
        return None, why
    try:
        return CEngine(lib, data.tag, data, runtime), None
    except (OSError, AttributeError) as e:
        return None, f"cannot bind the C step {lib._name}: {e}"

_copyto = np.copyto
_INF = float("inf")
_OK = StepStatus.OK
_QP_STATUS = {1: "MAX_ITER", 2: "NOT_CONVEX", 3: "NONFINITE"}
"""The box QP's codes (flatmpc_boxqp.h) other than SOLVED = 0, for the fallback events."""


def build_engine(c: Any) -> tuple[Any | None, str | None]:
    """The C step of controller ``c`` as its options say: ``(engine, None)``, or ``(None, why)`` where the step
    stays in Python (``engine="auto"``; ``engine="python"``: ``(None, None)``); ConfigurationError for
    ``engine="c"`` where it cannot run in C."""
    o = c.options
    if o.engine == "python":
        return None, None
    eng, why = build_c_engine(c)
    if eng is None and (c.rows.A.shape[0] or c.force_limits):
        eng, why = _build_rows_engine(c)
    if eng is not None:
        return eng, None
    if o.engine == "c":
        raise ConfigurationError(
            f"MPCDFOptions.engine='c': {c.name} cannot run its step in C: {why}. Use engine='auto' "
            "(the C step where possible, else Python) or engine='python'."
        )
    return None, why


def engine_buffers(c: Any, eng: Any) -> dict[str, np.ndarray]:
    """The workspace's buffers (:class:`~.state.Workspace` fields) in the C step ``eng``'s memory: the plan, u,
    z and the previewed dbar, and for the box step gs and the reference's g0s; a reference on a nonlinear map
    writes x_ref straight into the box step's input (bound to the tracker here)."""
    if getattr(eng, "rows", False) or getattr(eng, "nonlinear", False):  # (.c_engine_rows, .c_engine_nonlinear)
        bind = {"plan": eng.plan, "u": eng.u}
        if c.n_dbar:
            bind["dpred"] = eng.dpred  # the previewed dbar is read straight into the C state
        # the flat coordinates the C step computed (the fallback's law reads them)
        bind["z"] = eng.fields["z"] if getattr(eng, "nonlinear", False) else eng.k.fields["z"]
        return bind
    bind = {"plan": eng.plan, "u": eng.u, "gs": eng.gs, "z": eng.z}
    if eng.n_preview:  # the previewed dbar is read straight into the C input
        bind["dpred"] = eng.preview[: eng.n_preview]
    if c._tracker is not None and c.linear:  # the reference terms go into the C step's g0s
        bind["g0s"] = eng.field("step_g0s")
    elif c._tracker is not None:  # x_ref and v_ref over the horizon are per-step inputs of the C step
        c._tracker.bind_states(eng.xref.reshape(c.Np, c.nx))  # x_ref is written straight into the input buffer
        eng.vref[:] = c._tracker.V
    return bind


def step_c_rows(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
    """``step`` with rows in C (:mod:`.c_engine_rows`); a failed QP goes to the controller's recovery
    and fallback with the C rows."""
    eng = ctrl._engine
    if ctrl._profile:
        t0 = time.perf_counter_ns()
    _copyto(eng.x, x)
    if ctrl.n_dbar:
        _copyto(eng.dbar, dbar[: ctrl.n_dbar] if ctrl._slice_dbar else dbar)
        if ctrl.preview_model:
            ctrl._read_preview(preview)  # checked, into the C state (ws.dpred is its view)
        else:  # the paper model (a constant feedback's kernel): dbar held over the horizon, as the rows hold it
            _copyto(eng.dpred_stages, eng.dbar)
    flag = eng.step(t)  # the reference read at t first (.c_engine_rows)
    if ctrl._profile:
        t1 = time.perf_counter_ns()
    return ctrl._finish_rows_step(eng, t, x, dbar, flag, eng.last_solves, t0 if ctrl._profile else 0,
                                  t1 if ctrl._profile else 0)


def finish_rows_step(ctrl: MPCDFController, eng: Any, t: float, x: np.ndarray, dbar: np.ndarray, flag: int, n: int,
                     t0: int, t1: int) -> np.ndarray:
    """The rest of a step with rows in C (linear and nonlinear maps) after its call: counters, u checked
    (the screen came with it), a failed QP (DAQP's ``flag`` not 1 or 2; ``eng.nonfinite``: no QP solved) to
    the controller's recovery and fallback with the C step's QP (``eng.step_qp()``) and its last QP point
    ``eng.x_qp``; ``t0``, ``t1`` [ns] the call's start and end for the timing breakdown."""
    st = ctrl.state
    st.n_qp += n
    st.last_unconstrained = False
    if flag == 1 or flag == 2:
        st.have_plan = True
        st.last_status = _OK
        st.fallback_run = 0
        u = eng.u
        if eng.u_ok[0] and (ctrl._guard._check is None or ctrl._guard.regular_above < eng.screen[0] < _INF):
            ctrl._remember_u(u)  # finite, within the limits and regular: nothing to correct
        else:
            ctrl._finish_screened(t, x, dbar, u, eng.screen[0])  # the screen came with u (inf: the full check)
    else:
        from flatmpc.qp import QPResult, QPStatus

        res = None if flag == eng.nonfinite else QPResult(
            eng.x_qp.copy(), QPStatus.PRIMAL_INFEASIBLE if flag == -1 else QPStatus.FAILED, 0, 0.0,
            float("nan"), np.zeros(ctrl.rows.A.shape[0]), np.zeros(ctrl.NU), str(flag))
        ctrl._apply(t, res, eng.step_qp())
        u = ctrl._input_map(x, dbar)
        ctrl._finish_u(t, x, dbar, u)
    ctrl.state.u_out = u
    if ctrl._profile:
        ctrl.timing[:] = (0.0, 0.0, (t1 - t0) * 1e-9, (time.perf_counter_ns() - t1) * 1e-9)
    st.last_v = ctrl.ws.v
    st.last_iterations = n
    st.n_iterations += n
    st.k += 1
    return u


def step_c(ctrl: MPCDFController, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
    """``step`` as one C call (module docstring); events and counters kept here.

    Written for its cost: ~2 us of Python around the C call (0.9 us) on the quarter car
    (np.copyto 0.56 us per input against 0.66 us for a slice assignment; one ``tolist`` of the
    status view 0.2 us against 0.25 us per ``int(view[i])``).
    """
    eng = ctrl._engine
    if eng.rows:
        return ctrl._step_c_rows(t, x, dbar, preview)
    if eng.nonlinear:
        return eng.step(ctrl, t, x, dbar, preview)
    if ctrl._profile:
        t0 = time.perf_counter_ns()
    _copyto(eng.x, x)
    if ctrl.n_dbar:
        _copyto(eng.dbar, dbar[: ctrl.n_dbar] if ctrl._slice_dbar else dbar)
    if eng.n_preview:
        ctrl._read_preview(preview)  # checked, into the C input buffer (ws.dpred is its view)
    if ctrl._tracker is not None and ctrl._tracker.live:
        ctrl._c_reference(t)
    eng.call()
    if ctrl._profile:
        t1 = time.perf_counter_ns()
    code, qs, iterations, why = eng.status.tolist()
    st = ctrl.state
    if qs >= 0:
        st.n_qp += 1
        st.last_unconstrained = False
    elif code == 0:
        st.n_unconstrained += 1
        st.last_unconstrained = True
    else:
        st.last_unconstrained = False
    st.have_plan = True
    u = eng.u
    if code:
        ctrl._c_fallback(t, why, qs, iterations)
    else:
        st.last_status = _OK
    if ctrl._guard._check is not None and why < 2:  # (why 2, 3: the C replaced u by a safe input)
        if eng.has_screen and not code:  # the screen came with u (hot_path's _finish_screened)
            ctrl._finish_screened(t, x, dbar, u, eng.screens[0 if qs < 0 else 1])
        else:
            ctrl._finish_u(t, x, dbar, u)
    if ctrl._profile:
        ctrl.timing[:] = (0.0, 0.0, (t1 - t0) * 1e-9, (time.perf_counter_ns() - t1) * 1e-9)
    st.last_v = ctrl.ws.v
    st.k += 1
    return u


def c_reference(ctrl: MPCDFController, t: float) -> None:
    """The reference's terms for this step, into the C state (:class:`~.references.ReferenceTracker`):
    g0s (linear map), or x_ref (from_flat of z_ref, with the previewed dbar under the preview model) and v_ref."""
    if not ctrl._tracker.moved(t, ctrl._engine.dbar):  # (x_ref follows a previewed dbar: moved every step)
        return
    if ctrl.linear:
        ctrl._refresh_reference_terms()
        return
    ctrl._ref_states()
    ctrl._engine.vref[:] = ctrl._tracker.V


def c_fallback(ctrl: MPCDFController, t: float, why: int, qs: int, iterations: int) -> None:
    """The event of a C step that fell back (``why`` = the C state's ``fallback_why``)."""
    from flatmpc.controllers.base import ControllerEvent

    st = ctrl.state
    st.last_status = StepStatus.FALLBACK
    if why == 3:
        st.events.append(ControllerEvent(
            st.k, float(t), "nonfinite_u", "input map returned a non-finite u (singular decoupling?); "
            f"applied the last input, u = {ctrl._engine.u.tolist()}."))
        return
    if why == 1:
        msg = f"QP status {_QP_STATUS.get(qs, qs)} (boxqp, {iterations} iterations)"
    else:
        msg = "non-finite flat coordinates or QP data"
    st.n_fallbacks += 1
    st.events.append(ControllerEvent(st.k, float(t), "fallback", f"{msg}; applied the shifted previous plan."))


def c_last_qp(ctrl: MPCDFController) -> Any:
    """The C step's last QP as a QPResult (scaled variables): SOLVED with 0 iterations on the
    unconstrained path, else the box QP's status; multipliers of the box from the gradient."""
    from flatmpc.qp import QPResult, QPStatus

    eng = ctrl._engine
    if getattr(eng, "nonlinear", False):
        return eng.last_qp()
    if eng.rows:  # the C step with rows: its last QP's solution and status
        xs = eng.k.fields["x_qp"].copy()
        ok = eng.last_flag in (1, 2)
        obj = float(0.5 * xs @ ctrl.Hs @ xs + eng.k.fields["gs"] @ xs)
        return QPResult(xs, QPStatus.SOLVED if ok else QPStatus.FAILED, eng.last_solves, 0.0, obj,
                        np.zeros(ctrl.rows.A.shape[0]), np.zeros(ctrl.NU), f"daqp {eng.last_flag}")
    _, qs, iterations, why = eng.status.tolist()
    xs = eng.plan / ctrl.Dv
    grad = ctrl.Hs @ xs + eng.gs
    at = (xs <= ctrl._lbs) | (xs >= ctrl._ubs)
    status = {0: QPStatus.SOLVED, 1: QPStatus.MAX_ITER}.get(qs, QPStatus.SOLVED if qs < 0 else QPStatus.FAILED)
    if why == 2 or (why == 1 and qs < 0):
        status = QPStatus.FAILED
    obj = float(0.5 * xs @ ctrl.Hs @ xs + eng.gs @ xs)
    m = ctrl.rows.A.shape[0]
    return QPResult(xs, status, max(iterations, 0), 0.0, obj, np.zeros(m), np.where(at, -grad, 0.0),
                    "unconstrained" if qs < 0 else f"boxqp {qs}")

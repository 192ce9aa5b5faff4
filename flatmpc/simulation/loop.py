"""The closed loop: a controller of the protocol on the full nonlinear plant.

Call contract
-------------
``simulate(system, controller, disturbance, duration, Ts, *, x0, p, options) -> SimulationResult``

* N = duration / Ts control steps (duration must be a whole number of steps), samples
  t_k = k Ts, k = 0..N.
* Before the loop: ``controller.reset()``; the disturbance is evaluated once on the whole grid
  (samples, the controller's preview beyond t_N, the RK4 stage times or the Hermite data of
  CVODES); dbar is built with ``controller.n_dbar_orders`` orders, derivative-major
  (``values (nt, orders, nd) -> (nt, orders*nd)``); the plant step is compiled once and bound to
  preallocated buffers (:class:`~flatmpc.compiled.fast.FastFunction`).
* A non-finite u or v anywhere (returned by the controller, reported as ``last_v``, or
  applied by the inner loop inside the step) is divergence, as is a non-finite state.
* Per step k: ``u = controller.step(t_k, x_k, dbar_k, preview_k)`` timed with
  ``time.perf_counter_ns``; u copied and checked; the plant integrated over [t_k, t_k + Ts) with
  u held (``input_hold="zoh"``) or with ``controller.last_v`` held and the input map evaluated
  at every stage (``"inner_loop"``; the logged u is then the input applied at t_k).
* ``progress`` (optional): a long loop's progress, every few seconds of wall time
  (:mod:`~flatmpc.simulation.progress`).
* The plant sees the disturbance at the stage times (RK4) or as a Hermite polynomial through
  d, d', d'' at both ends of the step (CVODES); the samples at the step's ends are taken
  1e-9 Ts inside the step, so that a profile with a kink or a jump in d'' on the grid gives
  each step its one-sided limits. The controller and the log see d at exactly t_k.
* After the loop: the system's quantities at (x_k, u_k, d_k), k < N, in one mapped call.
* Plant != model (:mod:`flatmpc.uncertainty`): ``p`` is the plant's truth; ``model_p`` (default:
  ``p``) is what the inner loop's input map uses, the controller's model. With
  ``options.measurement`` the controller receives ``x_k + n_x`` and ``dbar + n_d`` taken
  ``delay`` samples earlier; the log keeps the truth, ``metadata["x_measured"]`` the controller's
  view, ``metadata["measurement"]`` the noise model and its seed.

* With an estimator (``options.estimator``, :mod:`flatmpc.estimation`): per step k the sensors
  (``options.sensors``, else the system's) measure ``y_k = h(x_k, u_(k-1), d_k, p) + n_k`` on the
  plant (u_(k-1) the input acting just before t_k, zero at k = 0; under ``"inner_loop"`` the
  inner loop's input map at (x_k, v_(k-1), dbar_k)), the noise n_k from the sensors' seeded
  streams; on every m-th step for a slower rate. The estimator steps (predict with the input held
  over the last step, update with y_k), timed on its own with ``perf_counter_ns``, and the
  controller receives its x_hat, dbar_hat and preview (the chain's prediction) instead of the
  plant's. The estimator is built here (once per run) for the controller's ``n_dbar_orders`` and
  ``n_preview`` and the plant's hold, on the model's parameters (``model_p``, default ``p``),
  and started at x0 with its disturbance chains at zero; the result's ``estimate``
  (:class:`~flatmpc.simulation.result.EstimateLog`) keeps its estimate, covariance, the
  measurements and its step times.

The arrays given to the controller are read-only views of the simulator's buffers.

The loop's pieces: the time grid and the disturbance on it (:mod:`~flatmpc.simulation.grid`), the
inner loop's input map on the model's parameters (:mod:`~flatmpc.simulation.inner_loop`), the
sensors and the estimator (:mod:`~flatmpc.simulation.sensing`), the loop's own events
(:mod:`~flatmpc.simulation.events`, :data:`WARNING_EVENTS`) and the result
(:mod:`~flatmpc.simulation.assembly`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

import flatmpc.simulation.progress as loop_progress
from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import Controller, ControllerEvent
from flatmpc.errors import ConfigurationError, DimensionError, DivergenceError
from flatmpc.roads.base import Disturbance
from flatmpc.simulation.assembly import _build_result, _with_casadi_lines
from flatmpc.simulation.events import (
    _SINGULAR_HINT,
    WARNING_EVENTS,
    _events_before,
    _integrator_events,
    _startup_events,
)
from flatmpc.simulation.grid import _backward_differences, _evaluate, _plant_disturbance, _readonly, _steps
from flatmpc.simulation.inner_loop import _inner_loop_model
from flatmpc.simulation.memory import check_memory
from flatmpc.simulation.options import SimulationOptions
from flatmpc.simulation.plant import make_plant
from flatmpc.simulation.progress import LoopProgress, ProgressCallback
from flatmpc.simulation.quiet import casadi_output
from flatmpc.simulation.result import SimulationResult
from flatmpc.simulation.sensing import _Estimation
from flatmpc.system import FlatSystem
from flatmpc.uncertainty import dbar_signal_names

__all__ = ["WARNING_EVENTS", "simulate"]

_DEFAULT_OPTIONS = SimulationOptions()


def simulate(
    system: FlatSystem,
    controller: Controller,
    disturbance: Disturbance | None,
    duration: float,
    Ts: float,
    *,
    x0: np.ndarray | dict[str, float] | None = None,
    p: np.ndarray | None = None,
    options: SimulationOptions = _DEFAULT_OPTIONS,
    model_p: np.ndarray | None = None,
    estimator: Any = None,
    progress: ProgressCallback | None = None,
) -> SimulationResult:
    """Simulate ``controller`` in closed loop with the nonlinear plant of ``system``.

    Parameters
    ----------
    system : FlatSystem
        The plant (its full nonlinear dynamics f).
    controller : Controller
        Any controller of the protocol (:mod:`flatmpc.controllers.base`); it is ``reset()``
        first.
    disturbance : Disturbance or None
        The exogenous signal d(t) (e.g. a road profile); None means d = 0.
    duration : float
        Simulated time [s]; a whole number of sample times.
    Ts : float
        Control sample time [s].
    x0 : array of shape (nx,) or mapping of state name to value, optional
        Initial state (default 0).
    p : array of shape (np,), optional
        Plant parameters (default ``system.p_default``).
    options : SimulationOptions
        Integrator, input hold, divergence limit, measurement noise and delay.
    model_p : array of shape (np,), optional
        Parameters of the controller's model used by ``input_hold="inner_loop"``'s input map
        and by the estimator (default: ``p``, perfect knowledge); the plant's dynamics always
        use ``p``.
    estimator : {"ekf", "ukf"}, EstimatorOptions, a built estimator, or None
        Shorthand for ``options.estimator`` (replaces it when given).
    progress : callable, optional
        Called with a :class:`~flatmpc.simulation.progress.LoopProgress` while a long loop runs
        (after :data:`~flatmpc.simulation.progress.FIRST_REPORT` s of wall time, then every
        :data:`~flatmpc.simulation.progress.REPORT_EVERY` s; never for a short run).

    Returns
    -------
    SimulationResult
        The log (``metadata`` holds the integrator, substeps, input hold, disturbance name and
        the wall time of the loop [s]).

    Raises
    ------
    DivergenceError
        Non-finite u or x, or |x_i| beyond ``options.divergence_limit``; ``.result`` holds the log
        up to the step before (unless ``options.keep_going_on_divergence``).
    ConfigurationError, DimensionError
        Inconsistent arguments (the message says which and what to do).
    """
    if not isinstance(options, SimulationOptions):
        raise ConfigurationError(
            f"simulate: options must be a SimulationOptions, received {type(options).__name__}."
        )
    if estimator is not None:
        options = dataclasses.replace(options, estimator=estimator)
    N = _steps(duration, Ts)
    Ts = float(Ts)
    nx, nu, nd = system.nx, system.nu, system.nd
    check_memory(N, system, controller, options)  # before any array of N rows is allocated
    if disturbance is not None and int(disturbance.nd) != nd:
        raise DimensionError(
            f"simulate: disturbance {disturbance.name!r} has {disturbance.nd} channels, the system "
            f"{system.name!r} has nd = {nd} ({', '.join(system.disturbance_names) or 'none'})."
        )
    x_init = system.state_vector(x0)
    p_vec = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
    if p_vec.shape != (system.n_p,):
        raise DimensionError(
            f"simulate: p must have shape ({system.n_p},) ({', '.join(system.parameter_names)}), "
            f"received {np.shape(p)}. Use system.params(name=value)."
        )
    system.check_parameter_vector(p_vec, "simulate: the plant's")  # finite and physical, before any work
    if model_p is not None:
        system.check_parameter_vector(np.asarray(model_p, dtype=float).reshape(-1), "simulate: the model's")
    n_orders = int(controller.n_dbar_orders)
    n_preview = int(controller.n_preview)
    if n_orders < 0 or n_preview < 0:
        raise ConfigurationError(
            f"controller {controller.name!r}: n_dbar_orders and n_preview must be >= 0, received "
            f"{n_orders} and {n_preview}."
        )
    inner = options.input_hold == "inner_loop"
    if inner and not getattr(controller, "flat_input_hold", False):
        raise ConfigurationError(
            f"SimulationOptions.input_hold='inner_loop' holds the auxiliary input v of a flat controller and "
            f"evaluates its input map continuously, but controller {controller.name!r} computes u itself "
            "(flat_input_hold is False). Use input_hold='zoh' for it."
        )
    limits = options.state_limits(system)
    meas = options.measurement
    if meas is not None:
        meas.check_names(system.state_names, system.disturbance_names, n_orders)

    # ---------------------------------------------------------------- plant and disturbance
    plant = make_plant(system, Ts, _inner_loop_model(system, options, p_vec, model_p) if inner else options)
    # CVODES cannot be generated to C: its step always runs on CasADi's buffer path.
    ff = FastFunction(plant.function, mode="buffer" if options.integrator == "cvodes" else options.fast_mode)
    need = max(3, n_orders, plant.hermite_orders, plant.stage_orders)
    max_order = getattr(disturbance, "max_order", need - 1) if disturbance is not None else need - 1
    if need - 1 > max_order:
        raise ConfigurationError(
            f"simulate: need derivatives of d up to order {need - 1} (controller {controller.name!r} asks for "
            f"{n_orders} orders), but disturbance {disturbance.name!r} supports up to {max_order}."  # type: ignore[union-attr]
        )
    nt = max(N + 1, N + n_preview)
    t_grid = np.arange(nt) * Ts
    vals = _evaluate(disturbance, nd, t_grid, need - 1)  # (nt, need, nd)
    d_log = vals[: N + 1, :3, :].copy()
    seen = vals[:, :n_orders, :]
    if options.disturbance_derivatives == "backward_difference" and n_orders > 1:
        seen = _backward_differences(disturbance, nd, t_grid, Ts, n_orders, vals[:, 0, :])
    dbar_all = np.ascontiguousarray(seen.reshape(nt, n_orders * nd))
    if meas is not None:
        noise_x, noise_dbar = meas.realize(
            system.state_names, dbar_signal_names(system.disturbance_names, n_orders), N + 1, nt, Ts
        )
        dbar_all += noise_dbar
    dbar_ro = _readonly(dbar_all)
    no_preview = _readonly(np.zeros((0, n_orders * nd)))
    est = _Estimation(system, options, Ts, N, n_orders, n_preview, p_vec, model_p, vals) \
        if options.estimator is not None else None
    dist = _plant_disturbance(plant, disturbance, nd, t_grid, N, Ts)

    # ---------------------------------------------------------------- buffers
    x_log = np.empty((N + 1, nx))
    x_log[0] = x_init
    u_log = np.empty((N, nu))
    v_log = np.full((N, nu), np.nan)
    status = np.zeros(N, dtype=np.int8)
    times = np.zeros(N, dtype=np.int64)
    xm_log = np.empty((N + 1, nx)) if meas is not None else x_log  # the controller's view of x
    xm_ro = _readonly(xm_log)
    delay = meas.delay if meas is not None else 0
    arg_x, arg_w, arg_d = ff.arg["x"], ff.arg[plant.input_name], ff.arg[plant.disturbance_input]
    ff.arg["p"][:] = p_vec
    x_next = ff.res["x_next"]
    u0 = ff.res.get("u0")
    held0 = ff.res.get("held")
    arg_hold = ff.arg.get("u_hold")
    sim_events = _startup_events(system, controller, options) + _integrator_events(system, options, Ts, x_init, p_vec)
    has_v = False
    limit_reported = False
    ushape = (nu,)
    perf = time.perf_counter_ns
    excess = np.empty(nx)

    def result(n_done: int, diverged: bool = False) -> SimulationResult:
        res = _build_result(
            system, controller, Ts, t_grid, x_log, u_log, v_log if has_v else None, d_log, status, times, p_vec,
            sim_events, options, disturbance, n_done, wall_start, diverged, ff.mode,
        )
        if est is not None:
            res = dataclasses.replace(res, estimate=est.log(n_done),
                                      metadata={**res.metadata, **est.describe(n_done)})
        if meas is None and model_p is None:
            return res
        extra: dict[str, Any] = {"model_p": (p_vec if model_p is None else np.asarray(model_p, float)).tolist()}
        if meas is not None:
            extra["measurement"] = meas.describe()
            extra["x_measured"] = xm_log[:n_done].tolist()
        return dataclasses.replace(res, metadata={**res.metadata, **extra})

    def diverge(k: int, what: str, bad: np.ndarray | None, fatal: bool, hint: str = "") -> SimulationResult | None:
        """Raise, record, or end the run early (see SimulationOptions.keep_going_on_divergence)."""
        nonlocal limit_reported
        detail = ""
        if bad is not None:
            idx = [i for i in range(nx) if not (abs(bad[i]) <= limits[i])]
            detail = "; offending states: " + ", ".join(
                f"{system.state_names[i]} = {bad[i]:.4g} {system.states[i].unit} (limit {limits[i]:.4g})" for i in idx
            )
        events = _events_before(controller, sim_events)
        msg = (
            f"closed loop diverged at step {k} (t = {k * Ts:.4f} s) with controller {controller.name!r}: {what}"
            f"{detail}. The log up to t = {k * Ts:.4f} s is attached (DivergenceError.result). "
            + (hint or (f"Before it, {events}; the closed loop was not the controller's own: fix their cause (the "
                        "events' messages say it) before the gains." if events else
                        "The controller reported no event before it (no fallback, clip or singularity): check its "
                        "gains or poles and the sample time; if the motion is physical, raise "
                        "SimulationOptions.divergence_limit."))
        )
        advice = getattr(controller, "divergence_advice", None)
        own = advice() if callable(advice) else None
        if own:
            msg += f" The controller's own diagnosis: {own}"
        if options.keep_going_on_divergence:
            if not fatal:
                if not limit_reported:
                    sim_events.append(ControllerEvent(k, k * Ts, "divergence", msg))
                    limit_reported = True
                return None
            sim_events.append(ControllerEvent(k, k * Ts, "divergence", msg))
            return result(k, diverged=True)
        raise DivergenceError(msg, step=k, controller=controller.name, result=result(k, diverged=True))

    wall_start = time.perf_counter()
    if not np.all(np.abs(x_init) <= limits):
        raise ConfigurationError(
            f"simulate: the initial state {dict(zip(system.state_names, x_init.tolist(), strict=True))} is not "
            f"finite or beyond the divergence limit {limits.tolist()}; give a physical x0 or raise "
            "SimulationOptions.divergence_limit."
        )

    controller.reset()
    if est is not None:
        est.reset(x_init)
    wall_start = time.perf_counter()
    loop_start = perf()

    def report(callback: ProgressCallback, k: int, now: int) -> None:
        slow = int(np.argmax(times[:k]))
        callback(LoopProgress(k, N, Ts, (now - loop_start) * 1e-9, float(times[slow]) * 1e-9, slow))

    def run_loop() -> SimulationResult:
        nonlocal has_v
        next_report = loop_start + int(loop_progress.FIRST_REPORT * 1e9)
        for k in range(N):
            if progress is not None and k and (now := perf()) >= next_report:  # a long run says where it is
                report(progress, k, now)
                next_report = now + int(loop_progress.REPORT_EVERY * 1e9)
            tk = k * Ts
            j = k
            if est is not None:  # the sensors on the plant, the estimator's step: what the controller sees
                est.step(k, x_log[k])
                t0 = perf()
                uk = controller.step(tk, est.x_ro, est.dbar_ro, est.preview_ro)
                times[k] = perf() - t0
            else:
                if meas is not None:  # the measurement taken `delay` samples ago, with its noise
                    j = k - delay if k >= delay else 0
                    np.add(x_log[j], noise_x[j], out=xm_log[k])
                preview = dbar_ro[j + 1 : j + 1 + n_preview] if n_preview else no_preview
                t0 = perf()
                uk = controller.step(tk, xm_ro[k], dbar_ro[j], preview)
                times[k] = perf() - t0
            if np.shape(uk) != ushape:
                raise DimensionError(
                    f"controller {controller.name!r}.step returned u of shape {np.shape(uk)} at step {k}; expected "
                    f"({nu},) ({', '.join(system.input_names)})."
                )
            u_log[k] = uk
            status[k] = controller.last_status
            lv = controller.last_v
            if lv is not None:
                v_log[k] = lv
                has_v = True
            elif inner:
                raise ConfigurationError(
                    f"SimulationOptions.input_hold='inner_loop' holds the controller's auxiliary input v, but "
                    f"controller {controller.name!r} reports last_v = None. Use input_hold='zoh' for it."
                )
            if lv is not None and not np.isfinite(v_log[k].sum()):  # nan or inf in the held / reported v
                early = diverge(k, f"the controller reported a non-finite auxiliary input v = {v_log[k].tolist()}",
                                None, True)
                if early is not None:
                    return early
            us = u_log[k].sum()
            if not us - us == 0.0:  # nan or inf somewhere in u
                early = diverge(k, f"the controller returned a non-finite input u = {u_log[k].tolist()}", None, True)
                if early is not None:
                    return early
            if est is not None:  # the input held over this step, for the estimator's next prediction
                est.held(u_log[k], v_log[k])
            arg_x[:] = x_log[k]
            arg_w[:] = v_log[k] if inner else u_log[k]
            arg_d[:] = dist[k]
            if arg_hold is not None:  # where the inner loop's input map is singular it holds the controller's u
                arg_hold[:] = u_log[k]
            ff()
            if inner:
                if held0 is not None and held0[0]:
                    sim_events.append(ControllerEvent(k, tk, "singular", (
                        f"the inner loop's input map is singular at t = {tk:.4f} s (x = {x_log[k].tolist()}, v = "
                        f"{v_log[k].tolist()}): the decoupling matrix is within the derivation's singular tolerance, "
                        f"so the plant holds the controller's u = {u_log[k].tolist()} there instead.")))
                u_log[k] = u0  # the input the inner loop applies at t_k
                if not np.isfinite(u_log[k].sum()):  # not reached through the guard: kept as the last line of defence
                    early = diverge(k, f"the inner loop's input map applied a non-finite u = {u_log[k].tolist()} "
                                    "inside the step", None, True, _SINGULAR_HINT)
                    if early is not None:
                        return early
            np.abs(x_next, out=excess)
            np.subtract(excess, limits, out=excess)
            if not excess.max() <= 0.0:  # beyond a limit, or nan / inf
                nonfinite = not np.isfinite(x_next).all()
                if limit_reported and not nonfinite:  # already recorded (keep_going_on_divergence)
                    x_log[k + 1] = x_next
                    continue
                what = "the plant state became non-finite" if nonfinite else "a state left the divergence limit"
                early = diverge(k, what, x_next.copy(), nonfinite)
                if early is not None:
                    return early
            x_log[k + 1] = x_next
        return result(N)

    # one BLAS thread while the loop runs: its linear algebra is small (a condensed Hessian of at most a
    # few hundred rows), and OpenBLAS's threads on a loaded or shared machine spin against each other
    # (a 100 x 100 inverse: 75 ms with them, 0.8 ms without, measured on a 2-core machine)
    # numpy's "invalid value" / "overflow" lines of a controller's arithmetic on non-finite data (a plan at a singular
    # start) are kept off the console as CasADi's are: the loop turns every such step into its own event
    quiet = {} if os.environ.get("FLATMPC_DEBUG") else {"invalid": "ignore", "divide": "ignore", "over": "ignore"}
    with casadi_output() as casadi_lines, threadpool_limits(limits=1, user_api="blas"), np.errstate(**quiet):
        try:
            res = run_loop()
        except DivergenceError as exc:
            if isinstance(exc.result, SimulationResult):
                exc.result = _with_casadi_lines(exc.result, casadi_lines)
            raise
    return _with_casadi_lines(res, casadi_lines)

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
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import casadi as ca
import numpy as np
from threadpoolctl import threadpool_limits

from flatmpc.compiled.fast import FastFunction
from flatmpc.controllers.base import Controller, ControllerEvent
from flatmpc.errors import ConfigurationError, DimensionError, DivergenceError, reraise_interrupt
from flatmpc.roads.base import Disturbance
from flatmpc.simulation.memory import check_memory
from flatmpc.simulation.options import SimulationOptions
from flatmpc.simulation.plant import make_plant
from flatmpc.simulation.quiet import casadi_output
from flatmpc.simulation.result import EstimateLog, SimulationResult
from flatmpc.system import FlatSystem
from flatmpc.uncertainty import dbar_signal_names

__all__ = ["WARNING_EVENTS", "simulate"]

WARNING_EVENTS = ("reference_limits", "hold_mismatch", "unverified_maps")
"""Event kinds the command line prints as warnings: a reference outside the limits (Experiment), a
controller that predicts with another input hold than the plant's (``hold_mismatch``, step 0), and a
controller built on flatness maps that failed their verification (``unverified_maps``, step 0)."""

_DEFAULT_OPTIONS = SimulationOptions()
_INSIDE = 1e-9
"""Offset [in Ts] of the disturbance samples at the ends of a step: d is evaluated at t_k + 1e-9 Ts
and t_k+1 - 1e-9 Ts, so a road with a breakpoint on the grid (the paper's profile at 3.5, 5, ...
s) gives each step its one-sided limits from inside the step."""


def _events_before(controller: Controller, sim_events: list[ControllerEvent]) -> str:
    """What the controller (and the loop) reported so far: counts by kind and the last event, or ''."""
    own = getattr(controller, "events", None)
    events = [*(own if isinstance(own, list) else []), *sim_events]
    events = [e for e in events if isinstance(e, ControllerEvent) and e.kind not in WARNING_EVENTS]
    if not events:
        return ""
    counts: dict[str, int] = {}
    for e in events:
        counts[e.kind] = counts.get(e.kind, 0) + 1
    last = max(events, key=lambda e: e.step)
    text = " ".join(last.message.split())
    text = text if len(text) <= 200 else text[:197] + "..."
    kinds = ", ".join(f"{n} {kind}" for kind, n in sorted(counts.items(), key=lambda kv: -kv[1]))
    return f"the controller reported {kinds} event(s), the last at step {last.step} ({last.kind}: {text})"


def _steps(duration: float, Ts: float) -> int:
    if not (isinstance(Ts, (int, float)) and math.isfinite(Ts) and Ts > 0):
        raise ConfigurationError(f"simulate: Ts must be a finite sample time > 0 [s], received {Ts!r}.")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ConfigurationError(f"simulate: duration must be finite and > 0 [s], received {duration!r}.")
    n = round(duration / Ts)
    if n < 1 or abs(n * Ts - duration) > 1e-9 * max(1.0, duration):
        raise ConfigurationError(
            f"simulate: duration must be a whole number of sample times; received duration = {duration} s "
            f"and Ts = {Ts} s ({duration / Ts:.6g} steps). Give e.g. duration = {max(n, 1) * Ts:g} s."
        )
    return n


def _evaluate(disturbance: Disturbance | None, nd: int, t: np.ndarray, order: int) -> np.ndarray:
    """d and its derivatives 0..order at times t, shape (len(t), order + 1, nd); zeros without a disturbance."""
    if disturbance is None or nd == 0:
        return np.zeros((t.size, order + 1, nd))
    vals = np.asarray(disturbance.evaluate(t, order), dtype=float)
    if vals.shape != (t.size, order + 1, nd):
        raise DimensionError(
            f"disturbance {getattr(disturbance, 'name', '?')!r}.evaluate(t, {order}): expected shape "
            f"({t.size}, {order + 1}, {nd}), received {vals.shape}. See flatmpc.roads.base for the contract."
        )
    if not np.all(np.isfinite(vals)):
        raise ConfigurationError(
            f"disturbance {getattr(disturbance, 'name', '?')!r} returned non-finite values on "
            f"[{t.min():g}, {t.max():g}] s; a disturbance must be finite everywhere (flat outside its data)."
        )
    return vals


def _backward_differences(
    disturbance: Disturbance | None, nd: int, t: np.ndarray, Ts: float, n_orders: int, d0: np.ndarray
) -> np.ndarray:
    """d and its backward-difference derivatives on the grid t, shape (len(t), n_orders, nd).

    Order j at sample k is the j-th backward difference of d(k), ..., d(k - j) divided by Ts^j
    (the paper's zrd and zr2d for j = 1, 2); samples before t = 0 come from the profile itself.
    """
    m = n_orders - 1
    before = _evaluate(disturbance, nd, t[0] - Ts * np.arange(m, 0, -1), 0)[:, 0, :]  # d(-m Ts) .. d(-Ts)
    h = np.concatenate([before, d0], axis=0)  # (m + nt, nd)
    out = np.empty((t.size, n_orders, nd))
    out[:, 0, :] = d0
    diff = h
    for j in range(1, n_orders):
        diff = (diff[1:] - diff[:-1]) / Ts  # j-th backward difference, aligned to its last sample
        out[:, j, :] = diff[m - j :]
    return out


def _readonly(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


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
    if plant.stage_offsets is not None:
        offs = plant.stage_offsets.copy()
        offs[0] += _INSIDE * Ts  # one-sided values inside the step (module docstring)
        offs[-1] -= _INSIDE * Ts
        st = (t_grid[:N, None] + offs[None, :]).reshape(-1)
        so = plant.stage_orders
        sv = _evaluate(disturbance, nd, st, max(so - 1, 0))[:, :so, :]  # (N*S, so, nd)
        S = plant.stage_offsets.size
        # (N, S, so*nd) derivative-major per stage -> (N, so*nd, S) as the plant input wants
        dist = np.ascontiguousarray(sv.reshape(N, S, so * nd).transpose(0, 2, 1))
    else:
        K = plant.hermite_orders
        ends = _evaluate(disturbance, nd, np.concatenate([t_grid[:N] + _INSIDE * Ts, t_grid[1 : N + 1] - _INSIDE * Ts]),
                         K - 1)
        a = ends[:N].transpose(0, 2, 1)  # (N, nd, K): right limits at t_k
        b = ends[N:].transpose(0, 2, 1)  # left limits at t_k+1
        dist = np.ascontiguousarray(np.concatenate([a, b], axis=2))  # (N, nd, 2K)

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
    sim_events: list[ControllerEvent] = []
    held = getattr(controller, "prediction_hold", None)  # "v" / "u": what a flat MPC predicts with
    if held is not None and held != ("u" if options.input_hold == "zoh" else "v"):
        sim_events.append(ControllerEvent(0, 0.0, "hold_mismatch", (
            f"{controller.name} predicts with {held} held over each sample (prediction_hold={held!r}), but the plant "
            f"runs input_hold={options.input_hold!r}, which holds {'u' if options.input_hold == 'zoh' else 'v'}: its "
            f"prediction is not the plant's. Build it with prediction_hold={'u' if held == 'v' else 'v'!r} (the "
            "factories choose it from the scenario's input_hold).")))
    ver = getattr(getattr(controller, "maps", None), "verification", None)
    if ver is not None and not getattr(ver, "passed", True):
        sim_events.append(ControllerEvent(0, 0.0, "unverified_maps", (
            f"{controller.name} runs on flatness maps of {system.name!r} that failed their verification: "
            f"{ver.message}. Its inputs may be wrong where the maps fail; shrink the box to where the system operates "
            "(Signal.range or derive_flatness(box=...)) and derive again.")))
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
                                      metadata={**res.metadata, **est.describe()})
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
    def run_loop() -> SimulationResult:
        nonlocal has_v
        for k in range(N):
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
    with casadi_output() as casadi_lines, threadpool_limits(limits=1, user_api="blas"):
        try:
            res = run_loop()
        except DivergenceError as exc:
            if isinstance(exc.result, SimulationResult):
                exc.result = _with_casadi_lines(exc.result, casadi_lines)
            raise
    return _with_casadi_lines(res, casadi_lines)


class _Estimation:
    """The sensors on the plant and the estimator between them and the controller (module docstring)."""

    def __init__(self, system: FlatSystem, options: SimulationOptions, Ts: float, N: int, n_orders: int,
                 n_preview: int, p_vec: np.ndarray, model_p: np.ndarray | None, vals: np.ndarray) -> None:
        from flatmpc.estimation import make_estimator
        from flatmpc.estimation.factory import resolve_sensors
        from flatmpc.estimation.options import as_options

        spec = options.estimator
        self.Ts = Ts
        self.sensors = resolve_sensors(system, options.sensors, "simulate")
        self.period = self.sensors.period_steps(Ts)
        mp = p_vec if model_p is None else np.asarray(model_p, dtype=float).reshape(-1)
        self.inner = options.input_hold == "inner_loop"
        maps = _inner_loop_model(system, options, p_vec, model_p).maps if self.inner else options.maps
        if callable(getattr(spec, "step", None)) and not isinstance(spec, str):
            self.est = spec
            self.spec_desc: dict[str, Any] = {"kind": str(getattr(spec, "name", type(spec).__name__))}
        else:
            opts = as_options(spec)
            self.est = make_estimator(opts, system, sensors=self.sensors, Ts=Ts, n_dbar_orders=n_orders,
                                      n_preview=n_preview, hold=options.input_hold, maps=maps, p=mp,
                                      substeps=options.substeps, input_limits=options.input_limits)
            self.spec_desc = opts.describe()
        e = self.est
        n_dbar = n_orders * system.nd
        if int(e.n_dbar) != n_dbar or tuple(np.shape(e.preview)) != (n_preview, n_dbar):
            raise DimensionError(
                f"simulate: the estimator gives dbar of {e.n_dbar} entries and a preview of shape "
                f"{np.shape(e.preview)}; "
                f"the controller reads {n_dbar} and ({n_preview}, {n_dbar}). Build it for the controller's "
                "n_dbar_orders and n_preview (make_estimator(..., n_dbar_orders=, n_preview=))."
            )
        self.x_ro, self.dbar_ro, self.preview_ro = _readonly(e.x_hat), _readonly(e.dbar_hat), _readonly(e.preview)
        self.names = tuple(e.names)
        ns, ny, nu = len(self.names), self.sensors.ny, system.nu
        self.h = FastFunction(self.sensors.measurement_function(system), mode=options.fast_mode
                              if options.integrator != "cvodes" else "buffer")
        self.h.arg["p"][:] = p_vec
        self.noise = self.sensors.noise(N + 1, Ts)
        self.d_true = vals[:, 0, :]  # d at the samples (the plant's truth)
        self.fu = None
        if self.inner:
            from flatmpc.simulation.plant import _inner_rhs

            assert maps is not None
            _, f_u, _ = _inner_rhs(system, maps, options.input_limits)
            self.fu = FastFunction(f_u, mode=options.fast_mode if options.integrator != "cvodes" else "buffer")
            self.fu.arg["p"][:] = mp
            no = maps.n_dbar_orders
            self.dbar_true = np.ascontiguousarray(vals[:, :no, :].reshape(vals.shape[0], -1))
        self.w = np.zeros(2 * nu if self.inner else nu)
        self.u_prev = np.zeros(nu)
        self.s_log = np.zeros((N, ns))
        self.P_log = np.zeros((N, ns, ns))
        self.y_log = np.zeros((N, ny))
        self.innov = np.zeros((N, ny))
        self.measured = np.zeros(N, dtype=bool)
        self.times = np.zeros(N, dtype=np.int64)
        self.kind = str(self.spec_desc.get("kind", "estimator"))

    def reset(self, x0: np.ndarray) -> None:
        self.est.reset(x0)
        self.w[:] = 0.0
        self.u_prev[:] = 0.0

    def step(self, k: int, xk: np.ndarray) -> None:
        """Measure at t_k on the plant, step the estimator (timed), log."""
        h = self.h
        h.arg["x"][:] = xk
        if self.fu is not None:  # the inner loop's input just before t_k: its map at (x_k, v_(k-1), dbar_k)
            self.fu.arg["x"][:] = xk
            self.fu.arg["w"][:] = self.w
            self.fu.arg["dbar"][:] = self.dbar_true[k]
            self.fu()
            h.arg["u"][:] = self.fu.res["u"]
        else:
            h.arg["u"][:] = self.u_prev
        h.arg["d"][:] = self.d_true[k]
        h()
        y = self.y_log[k]
        np.add(h.res["y"], self.noise[k], out=y)
        upd = k % self.period == 0
        t0 = time.perf_counter_ns()
        self.est.step(y, self.w, k > 0, upd)
        self.times[k] = time.perf_counter_ns() - t0
        self.measured[k] = upd
        self.s_log[k] = self.est.s
        self.P_log[k] = self.est.P.reshape(self.P_log.shape[1:])
        self.innov[k] = self.est.innovation
        if not upd:
            y[:] = 0.0

    def held(self, u: np.ndarray, v: np.ndarray) -> None:
        """The controller's u (and v) held over step k: the estimator's next prediction input."""
        self.u_prev[:] = u
        if self.inner:
            nu = u.size
            self.w[:nu] = v
            self.w[nu:] = u
        else:
            self.w[:] = u

    def log(self, n: int) -> EstimateLog:
        return EstimateLog(self.kind, self.names, self.s_log[:n].copy(), self.P_log[:n].copy(), self.sensors.names,
                           self.y_log[:n].copy(), self.measured[:n].copy(), self.innov[:n].copy(),
                           self.times[:n] * 1e-9)

    def describe(self) -> dict[str, Any]:
        return {"estimator": self.spec_desc, "sensors": self.sensors.describe(self.Ts), "estimator_eval":
                getattr(self.est, "mode", None)}


_SINGULAR_HINT = ("The flatness input map is not defined there (a singular decoupling matrix or a non-finite "
                  "value): start away from the singular set (flatmpc derive reports it), limit the states away from "
                  "it, or choose another flat output.")


def _with_casadi_lines(res: SimulationResult, lines: list[str]) -> SimulationResult:
    """``res`` with what CasADi wrote to stderr during the loop in ``metadata["casadi_messages"]`` (if any)."""
    if not lines:
        return res
    return dataclasses.replace(res, metadata={**res.metadata, "casadi_messages": list(lines)})


def _inner_loop_model(
    system: FlatSystem, options: SimulationOptions, p_vec: np.ndarray, model_p: np.ndarray | None
) -> SimulationOptions:
    """Options whose maps' input map uses the model's parameters, not the plant's (plant != model)."""
    if model_p is None:
        return options
    mp = np.asarray(model_p, dtype=float).reshape(-1)
    if mp.shape != (system.n_p,):
        raise DimensionError(
            f"simulate: model_p must have shape ({system.n_p},) ({', '.join(system.parameter_names)}), "
            f"received {np.shape(model_p)}."
        )
    if np.array_equal(mp, p_vec):
        return options
    maps = options.maps
    assert maps is not None  # inner_loop needs maps (SimulationOptions)
    f = maps.input_map
    for sym in (ca.SX, ca.MX):
        try:
            args = [sym.sym(f.name_in(i), f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
            out = f(*args[:3], ca.DM(mp))
            break
        except (RuntimeError, NotImplementedError, TypeError) as exc:
            reraise_interrupt(exc)
            if sym is ca.MX:
                raise
    fixed = ca.Function(f"{f.name()}_model", args, [out], [f.name_in(i) for i in range(f.n_in())], [f.name_out(0)])
    return dataclasses.replace(options, maps=dataclasses.replace(maps, input_map=fixed))


def _build_result(
    system: FlatSystem,
    controller: Controller,
    Ts: float,
    t_grid: np.ndarray,
    x_log: np.ndarray,
    u_log: np.ndarray,
    v_log: np.ndarray | None,
    d_log: np.ndarray,
    status: np.ndarray,
    times: np.ndarray,
    p_vec: np.ndarray,
    sim_events: list[ControllerEvent],
    options: SimulationOptions,
    disturbance: Disturbance | None,
    n: int,
    wall_start: float,
    diverged: bool,
    plant_eval: str,
) -> SimulationResult:
    wall = time.perf_counter() - wall_start
    x = x_log[: n + 1].copy()
    u = u_log[:n].copy()
    nq = len(system.quantities)
    if n and nq:
        qf = system.quantities_function.map(n)
        q = np.array(qf(x[:n].T, u.T, d_log[:n, 0, :].T, p_vec)).T.reshape(n, nq)
    else:
        q = np.zeros((n, nq))
    events = [e for e in controller.events if e.step <= n] + sim_events
    events.sort(key=lambda e: e.step)
    meta: dict[str, Any] = {
        "integrator": options.integrator,
        "substeps": options.substeps,
        "input_hold": options.input_hold,
        "disturbance": None if disturbance is None else disturbance.name,
        "wall_time": wall,
        "diverged": diverged,
        "plant_eval": plant_eval,
        "state_units": [sg.unit for sg in system.states],
        "input_units": [sg.unit for sg in system.inputs],
        "disturbance_units": [sg.unit for sg in system.disturbances],
    }
    # how the controller ran its steps, where it says (MPC-DF: "c" or "python", the QP backend in use and the
    # input its prediction holds, "v" or "u")
    for key, attr in (("controller_engine", "engine"), ("controller_solver", "solver_name"),
                      ("controller_prediction_hold", "prediction_hold")):
        val = getattr(controller, attr, None)
        if isinstance(val, str):
            meta[key] = val
    meta["controller_n_preview"] = int(getattr(controller, "n_preview", 0) or 0)  # disturbance samples it reads ahead
    return SimulationResult(
        system_name=system.name,
        controller_name=controller.name,
        Ts=Ts,
        t=t_grid[: n + 1].copy(),
        x=x,
        u=u,
        v=None if v_log is None else v_log[:n].copy(),
        d=d_log[: n + 1].copy(),
        q=q,
        step_time=times[:n] * 1e-9,
        status=status[:n].copy(),
        events=tuple(events),
        state_names=system.state_names,
        input_names=system.input_names,
        disturbance_names=system.disturbance_names,
        quantity_names=system.quantity_names,
        quantity_units=tuple(q_.unit for q_ in system.quantities),
        p=p_vec.copy(),
        metadata=meta,
    )


"""The sensors on the plant and the estimator between them and the controller, inside the closed loop.

Call contract
-------------
``_Estimation(system, options, Ts, N, n_orders, n_preview, p_vec, model_p, vals)`` is built once
per run when ``options.estimator`` is set (:mod:`flatmpc.simulation.loop`'s docstring says what
the loop does with it); ``vals`` is the disturbance on the grid, shape (nt, orders, nd). Per step
k: ``step(k, x_k)`` measures ``y_k = h(x_k, u_(k-1), d_k, p) + n_k`` on the plant and steps the
estimator (timed with ``perf_counter_ns``, updated on every ``period``-th step); the controller
then reads the read-only views ``x_ro`` (nx,), ``dbar_ro`` (n_orders*nd,) and ``preview_ro``
(n_preview, n_orders*nd); ``held(u, v)`` gives the input held over step k for the next
prediction. ``log(n)`` is the :class:`~flatmpc.simulation.result.EstimateLog` of the first n
steps, ``describe()`` the result's metadata entries.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import DimensionError
from flatmpc.simulation.grid import _readonly
from flatmpc.simulation.inner_loop import _inner_loop_model
from flatmpc.simulation.options import SimulationOptions
from flatmpc.simulation.result import EstimateLog
from flatmpc.system import FlatSystem


class _Estimation:
    """The sensors on the plant and the estimator between them and the controller (module docstring)."""

    def __init__(self, system: FlatSystem, options: SimulationOptions, Ts: float, N: int, n_orders: int,
                 n_preview: int, p_vec: np.ndarray, model_p: np.ndarray | None, vals: np.ndarray) -> None:
        from flatmpc.estimation import make_estimator
        from flatmpc.estimation.options import as_options
        from flatmpc.sensors import resolve_sensors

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

    def describe(self, n: int = 0) -> dict[str, Any]:
        """The run's metadata on its estimation; with the n logged steps, also the directions of the estimate the
        sensors do not observe along the run (:func:`flatmpc.estimation.observability.unobservable_directions` at
        its middle and last estimate)."""
        out = {"estimator": self.spec_desc, "sensors": self.sensors.describe(self.Ts), "estimator_eval":
               getattr(self.est, "mode", None)}
        model = getattr(self.est, "model", None)
        if n > 0 and model is not None:
            from flatmpc.estimation.observability import unobservable_directions

            p = np.asarray(self.est.p, dtype=float)
            pts = [(self.s_log[k].copy(), self.w.copy()) for k in sorted({n // 2, n - 1})]  # where it runs
            out["estimator_unobservable"] = unobservable_directions(model, p, pts)
        return out

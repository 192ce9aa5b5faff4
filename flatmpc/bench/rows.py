"""The experiment of each bench row: its scenario, its input hold, a binding box, the inner loop's cost.

:class:`RowExperiments` resolves a row's keys (:data:`flatmpc.bench.specs.ROW_KEYS`) into one
:class:`~flatmpc.experiment.Experiment` per (scenario, hold), and the v limits of ``box=binding``
rows (:func:`flatmpc.bench.qp_cases.binding_bounds`, once per row group: the pilot is the row's
reference configuration, so every backend of a group gets the same limits). :class:`BoxCounter`
counts run 0's solves with a bound active; :class:`InnerLoopTimer` replays and times the plant's
input-map evaluations under ``hold=inner_loop`` (:mod:`flatmpc.bench.runner`, protocol item 5).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from flatmpc.bench.specs import BenchOptions, CaseSpec, reference_spec
from flatmpc.errors import ConfigurationError

__all__ = ["BoxCounter", "InnerLoopTimer", "RowExperiments", "stdout_to_devnull"]


class _Silenced:
    """What :func:`stdout_to_devnull` yields: ``say(line)`` writes one line to the real standard output (the
    redirect paused around it), so that a long run's progress still reaches the user."""

    def __init__(self, fd: int | None = None, saved: int | None = None, null: int | None = None) -> None:
        self._fd, self._saved, self._null = fd, saved, null

    def say(self, say: Any, line: str) -> None:
        if self._fd is None:
            say(line)
            return
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os.dup2(self._saved, self._fd)
        try:
            say(line)
            with contextlib.suppress(Exception):
                sys.stdout.flush()
        finally:
            os.dup2(self._null, self._fd)


@contextlib.contextmanager
def stdout_to_devnull(active: bool) -> Iterator[_Silenced]:
    """Redirect file descriptor 1 to /dev/null (C libraries' printf included) while active; the yielded
    object's ``say(callback, line)`` passes a line through."""
    if not active:
        yield _Silenced()
        return
    try:
        fd = sys.__stdout__.fileno() if sys.__stdout__ is not None else 1
    except (AttributeError, ValueError, OSError):
        yield _Silenced()
        return
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    saved = os.dup(fd)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, fd)
        yield _Silenced(fd, saved, null)
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(null)


class BoxCounter:
    """Wraps a controller's QP adapter for run 0: counts the solves with a bound active."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        p = inner.current_problem()
        self._lb, self._ub = p.lb, p.ub
        self.active = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def solve(self, g: np.ndarray | None = None, **kw: Any) -> Any:
        from flatmpc.bench.qp_cases import box_active

        res = self._inner.solve(g, **kw)
        self.active += bool(res.ok and box_active(res.x, self._lb, self._ub))
        return res


class CStepBoxCounter:
    """The same count for an MPC-DF whose step runs in C (``engine == "c"``: no Python QP adapter to
    wrap): wraps the controller's ``step`` and reads the C plan after each solve."""

    def __init__(self, controller: Any) -> None:
        self.controller, self._step = controller, controller.step
        self._lb, self._ub = np.asarray(controller._lbs), np.asarray(controller._ubs)
        self.active = 0

    def __call__(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        from flatmpc.bench.qp_cases import box_active

        u = self._step(t, x, dbar, preview)
        eng = self.controller._engine
        code, qs = eng.status.tolist()[:2]
        self.active += bool(qs >= 0 and code == 0 and box_active(eng.plan / self.controller.Dv, self._lb, self._ub))
        return u


class InnerLoopTimer:
    """The plant's input-map evaluations of one step under ``hold=inner_loop``, replayed and timed.

    RK4 with M substeps evaluates ``u = input_map(x, v, dbar)`` at its 4 M stages plus once for
    the logged u (``4 M + 1`` per step, :mod:`flatmpc.simulation.plant`). Per step this object
    writes (x_k, v_k, dbar_k) into the FastFunction's buffers and evaluates it that many times,
    all inside one ``perf_counter_ns`` pair (module docstring, item 5).
    """

    def __init__(self, exp: Any, mode: str | None) -> None:
        from flatmpc.compiled.fast import FastFunction

        o = exp.options
        if o.integrator != "rk4":
            raise ConfigurationError(
                f"bench: hold=inner_loop is timed for the RK4 plant only (received integrator {o.integrator!r}, "
                "whose number of input-map evaluations per step varies). Use the RK4 plant."
            )
        self.n_eval = 4 * int(o.substeps) + 1
        self.maps = exp.maps
        self.ff = FastFunction(exp.maps.input_map, mode=mode or "auto")
        self.names = list(exp.maps.input_map.name_in())

    def times(self, result: Any) -> np.ndarray:
        """Per step of ``result``: wall time of the ``n_eval`` evaluations [s]."""
        maps, N = self.maps, result.n_steps
        if maps.n_dbar:
            dbar = np.ascontiguousarray(result.d[:N, : maps.n_dbar_orders, :].reshape(N, -1))
        else:
            dbar = np.zeros((N, 0))
        x, v = np.ascontiguousarray(result.x[:N]), np.ascontiguousarray(result.v[:N])
        ax, av, ad, ap = (self.ff.arg[n] for n in self.names)
        ap[:] = np.asarray(result.p, dtype=float).reshape(-1)
        ff, n, clock = self.ff, self.n_eval, time.perf_counter_ns
        out = np.empty(N)
        for k in range(N):
            xk, dk = x[k], dbar[k]
            av[:] = v[k]
            t0 = clock()
            for _ in range(n):
                ax[:] = xk
                ad[:] = dk
                ff()
            out[k] = (clock() - t0) * 1e-9
        return out


class RowExperiments:
    """One experiment per (scenario, hold, road) of the rows, and the binding v limits per row group."""

    def __init__(self, base: Any, opts: BenchOptions, say: Callable[[str], None]) -> None:
        self.base, self.opts, self.say = base, opts, say
        self._exps: dict[tuple[str | None, str, str | None, str | None], Any] = {}
        self._bounds: dict[tuple[int, str], dict[str, Any]] = {}
        self._shares: dict[tuple[int, str], float] = {}

    def hold_of(self, spec: CaseSpec) -> str:
        """The hold the row asks for (its ``hold=``, else the bench default)."""
        return str(spec.row.get("hold", self.opts.input_hold))

    def get(self, spec: CaseSpec) -> Any:
        from dataclasses import replace

        from flatmpc.experiment import Experiment

        name, hold, road = spec.row.get("scenario"), self.hold_of(spec), spec.row.get("road")
        est = spec.row.get("estimator")
        key = (name, hold, road, est)
        if key not in self._exps:
            base = self.base
            if name is not None or road is not None:
                # a named scenario through the model file's scenarios(); else the bench's own scenario
                sc = base.model.select_scenario(name) if name is not None else base.scenario
                dur = None if name is None else (None if self.opts.steps is None else self.opts.steps * sc.Ts)
                exp = Experiment.from_model(base.model, scenario=sc, road=road if road is not None else self.opts.road,
                                            duration=dur, input_hold=hold,  # type: ignore[arg-type]
                                            keep_going_on_divergence=True)
            elif hold != base.scenario.input_hold:
                exp = replace(base, scenario=replace(base.scenario, input_hold=hold),
                              options=replace(base.options, input_hold=hold))
            else:
                exp = base
            if est is not None:  # the row's controller reads the estimator's estimate from the model's sensors
                from flatmpc.sensors import resolve_sensors

                sens = exp.options.sensors or resolve_sensors(exp.system, None, f"bench row {spec.label!r}")
                exp = replace(exp, options=replace(exp.options, estimator=est, sensors=sens, measurement=None))
            n = round(exp.scenario.duration / exp.scenario.Ts)
            if n <= self.opts.warmup:
                raise ConfigurationError(
                    f"bench row {spec.label!r}: its experiment has {n} steps, not more than the {self.opts.warmup} "
                    "warm-up steps. Lower --warmup or give more --steps."
                )
            self._exps[key] = exp
        return self._exps[key]

    def factory_kwargs(self, spec: CaseSpec) -> dict[str, Any]:
        """The factory keywords of a row, with the binding v limits of ``box=binding`` rows."""
        kw = spec.kwargs
        if spec.row.get("box") != "binding":
            return kw
        from flatmpc.bench.qp_cases import binding_bounds

        exp = self.get(spec)
        pilot = reference_spec(spec)[0]  # same row keys and problem options, default implementation
        key = (id(exp), pilot.label)
        if key not in self._bounds:
            t0 = time.perf_counter()
            with stdout_to_devnull(self.opts.silence_backends):
                b = binding_bounds(exp, pilot.kwargs, self.opts.box_share, controller=spec.controller, strict=False)
            self._bounds[key] = {"v_min": b["v_min"], "v_max": b["v_max"]}
            self._shares[key] = float(b["box_share"])
            self.say(f"  box=binding for {pilot.label}: v in [{b['v_min']}, {b['v_max']}], box active on "
                     f"{100 * b['box_share']:.0f} % of the pilot's steps ({time.perf_counter() - t0:.1f} s)")
        return {**kw, **self._bounds[key]}

    def binding_shortfall(self, spec: CaseSpec) -> str | None:
        """Why a ``box=binding`` row cannot bind on this experiment (None: it can, or it is no such row).

        Valid after :meth:`factory_kwargs` of the row: the pilot's best share below the required one."""
        if spec.row.get("box") != "binding":
            return None
        key = (id(self.get(spec)), reference_spec(spec)[0].label)
        got = self._shares.get(key)
        if got is None or got >= self.opts.box_share:
            return None
        sc = self.get(spec).scenario
        return (f"no v limits bind on {100 * self.opts.box_share:.0f} % of this scenario's steps without the loop "
                f"diverging or falling back (at most {100 * got:.0f} % over {sc.duration:g} s); name the row to run it "
                "anyway, or use a scenario that excites the v box (--scenario default on the quarter car)")

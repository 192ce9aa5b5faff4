"""The simulations of ``flatmpc reproduce``: the paper's two controllers, references and diagnostics.

Call contract
-------------
::

    records = execute(DEFAULT_RUNS, duration=None, progress=print)   # -> tuple[RunRecord, ...]

Every run is described by a :class:`RunSpec` (controller name, role, and the way it departs from
the scenario of ``models/quarter_car.py``: input hold, road-derivative source, initial state,
controller overrides). :func:`execute` resolves one :class:`~flatmpc.experiment.Experiment` per
distinct variant (the model is loaded once), builds each controller through the registry,
simulates it and computes its :class:`~flatmpc.metrics.Metrics`.

Roles
-----
``"main"``
    MPC-DF and DF-FF, the two columns of the paper's Tables 2-3. A main run that fails is an
    error of the whole reproduction (``flatmpc reproduce`` exits 1).
``"reference"``
    Passive suspension and MPC-DF with road preview: reported beside the paper's controllers;
    a failure (divergence, solver error) is a finding, recorded with its time and message.
``"diagnostic"``
    Variants that explain where we differ from the paper (zero-order hold, Euler-differenced
    road derivatives, a wheel at rest at t = 0); failures are findings too.

A run fails when the simulator or the controller raises a :class:`~flatmpc.errors.FlatMPCError`
(e.g. :class:`~flatmpc.errors.DivergenceError` when a state leaves the divergence limit, 100
times its declared range). The log up to the failure is kept when the error carries one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from flatmpc.errors import ConfigurationError, DivergenceError, FlatMPCError, UnknownOptionError, reraise_interrupt
from flatmpc.metrics import Metrics, compute_metrics
from flatmpc.scenario import InitialState
from flatmpc.simulation import SimulationResult
from flatmpc.simulation.options import DerivativeSource, InputHold

__all__ = ["DEFAULT_RUNS", "MODEL", "Role", "RunRecord", "RunSpec", "execute", "run_by_id"]

MODEL = "quarter_car"
"""The bundled model of the paper's experiment."""

Role = Literal["main", "reference", "diagnostic"]
_ROLES = ("main", "reference", "diagnostic")
_HOLDS = ("zoh", "inner_loop")
_DERIVATIVES = ("analytic", "backward_difference")
_INITIAL = ("given", "flat_origin")


@dataclass(frozen=True)
class RunSpec:
    """One simulation of the reproduction.

    Parameters
    ----------
    id : str
        File-name-safe identifier (``"mpc-df_zoh"``); also the key in ``results.json``.
    controller : str
        Registry name of the controller (``"mpc-df"``, ``"dfff"``, ...).
    label : str
        Human-readable name for tables and the progress display.
    role : {"main", "reference", "diagnostic"}
        See the module docstring.
    input_hold : {"zoh", "inner_loop"} or None
        None: the scenario's (``"inner_loop"`` for the quarter car).
    disturbance_derivatives : {"analytic", "backward_difference"}
        Road derivatives handed to the controller (the plant always feels the true road).
    initial_state : {"given", "flat_origin"} or None
        None: the scenario's. ``"given"`` with the scenario's empty x0 is the state x0 = 0
        (car and wheel at rest).
    overrides : mapping
        Controller option overrides (fields of its options dataclass).
    purpose : str
        One line: what this run shows.
    """

    id: str
    controller: str
    label: str
    role: Role
    input_hold: InputHold | None = None
    disturbance_derivatives: DerivativeSource = "analytic"
    initial_state: InitialState | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    purpose: str = ""

    def __post_init__(self) -> None:
        if not self.id or any(c in self.id for c in "/\\ "):
            raise ConfigurationError(f"RunSpec.id must be a non-empty file-name-safe word, received {self.id!r}.")
        if self.role not in _ROLES:
            raise UnknownOptionError("run role", str(self.role), _ROLES)
        if self.input_hold is not None and self.input_hold not in _HOLDS:
            raise UnknownOptionError("input hold", str(self.input_hold), _HOLDS)
        if self.disturbance_derivatives not in _DERIVATIVES:
            raise UnknownOptionError("disturbance derivative source", str(self.disturbance_derivatives), _DERIVATIVES)
        if self.initial_state is not None and self.initial_state not in _INITIAL:
            raise UnknownOptionError("initial state", str(self.initial_state), _INITIAL)
        object.__setattr__(self, "overrides", MappingProxyType(dict(self.overrides)))

    @property
    def main(self) -> bool:
        """True for the paper's two controllers (their failure fails the reproduction)."""
        return self.role == "main"


DEFAULT_RUNS: tuple[RunSpec, ...] = (
    RunSpec("mpc-df", "mpc-df", "MPC-DF", "main", purpose="the paper's controller (eqs. 8-15), scenario settings"),
    RunSpec("dfff", "dfff", "DF-FF", "main", purpose="the paper's comparison controller (pole placement, eq. 15)"),
    RunSpec("passive", "passive", "passive", "reference", purpose="no actuator force: what the controllers improve on"),
    RunSpec("mpc-df-preview", "mpc-df-preview", "MPC-DF with preview", "reference",
            purpose="MPC-DF with the previewed road in its prediction (Dr kept)"),
    RunSpec("mpc-df_zoh", "mpc-df", "MPC-DF, zero-order hold of u", "diagnostic", input_hold="zoh",
            overrides={"prediction_hold": "v"},
            purpose="u held over Ts instead of the continuous inner loop (the paper's v-held prediction)"),
    RunSpec("mpc-df_zoh_u", "mpc-df", "MPC-DF predicting with u held, zero-order hold of u", "diagnostic",
            input_hold="zoh", overrides={"prediction_hold": "u"},
            purpose="the prediction holding what the plant holds (prediction_hold='u')"),
    RunSpec("dfff_zoh", "dfff", "DF-FF, zero-order hold of u", "diagnostic", input_hold="zoh",
            purpose="u held over Ts instead of the continuous inner loop"),
    RunSpec("mpc-df-preview_zoh", "mpc-df-preview", "MPC-DF with preview, zero-order hold of u", "diagnostic",
            input_hold="zoh", overrides={"prediction_hold": "v"},
            purpose="does the preview variant survive with u held over Ts (the paper's v-held prediction)"),
    RunSpec("mpc-df-preview_wide", "mpc-df-preview", "MPC-DF with preview, |v| <= 1e7", "diagnostic",
            overrides={"v_min": (-1e7,), "v_max": (1e7,)}, purpose="is the v bound the cause of a preview failure"),
    RunSpec("mpc-df_bd", "mpc-df", "MPC-DF, Euler-differenced road derivatives", "diagnostic",
            disturbance_derivatives="backward_difference", purpose="the paper's zrd, zr2d (eqs. 12, 15)"),
    RunSpec("dfff_bd", "dfff", "DF-FF, Euler-differenced road derivatives", "diagnostic",
            disturbance_derivatives="backward_difference", purpose="the paper's zrd, zr2d (eqs. 12, 15)"),
    RunSpec("dfff_zoh_bd", "dfff", "DF-FF, zero-order hold and Euler differences", "diagnostic", input_hold="zoh",
            disturbance_derivatives="backward_difference", purpose="a fully discrete DF-FF implementation"),
    RunSpec("mpc-df_x0", "mpc-df", "MPC-DF from x0 = 0 (wheel at rest)", "diagnostic", initial_state="given",
            purpose="the initial state the paper does not state"),
    RunSpec("dfff_x0", "dfff", "DF-FF from x0 = 0 (wheel at rest)", "diagnostic", initial_state="given",
            purpose="the initial state the paper does not state"),
)
"""The runs of ``flatmpc reproduce``, in execution order (each takes ~0.1-0.7 s)."""


@dataclass(frozen=True, eq=False)
class RunRecord:
    """The outcome of one :class:`RunSpec`.

    Attributes
    ----------
    spec : RunSpec
        What was run.
    result : SimulationResult or None
        The log (on failure: the log up to the failure when the error carried one, else None).
    metrics : Metrics or None
        Metrics of the complete run (None when it failed).
    wall_s : float
        Wall time of building the controller and simulating [s].
    input_hold : str
        The hold actually used (non-flat controllers always get ``"zoh"``).
    x0 : numpy.ndarray
        Initial state, shape (nx,).
    controller_summary : str
        The controller's ``describe()`` (or its repr).
    controller_options : mapping
        The controller's options dataclass as plain values (empty when it has none).
    controller_gains : mapping
        Gains the controller exposes as plain values: ``K`` and ``closed_loop_poles`` (DF-FF),
        ``hessian`` (MPC-DF's ``condition_numbers()``: cond(H), max |H - Rbar|, max diag H).
    error : str or None
        ``"<ErrorType>: message"`` when the run failed.
    failed_at_s : float or None
        Simulated time of the failure [s] (divergence step time), when known.
    """

    spec: RunSpec
    result: SimulationResult | None
    metrics: Metrics | None
    wall_s: float
    input_hold: str
    x0: np.ndarray
    controller_summary: str = ""
    controller_options: Mapping[str, Any] = field(default_factory=dict)
    controller_gains: Mapping[str, Any] = field(default_factory=dict)
    error: str | None = None
    failed_at_s: float | None = None

    @property
    def ok(self) -> bool:
        """True when the run completed and its metrics exist."""
        return self.error is None and self.metrics is not None

    @property
    def n_steps(self) -> int:
        """Control steps simulated (up to the failure for a failed run)."""
        return 0 if self.result is None else self.result.n_steps

    def progress_line(self, index: int, total: int, width: int = 46) -> str:
        """One line for the progress display: index, label (padded to ``width``), steps, wall time, status.

        A main run that fails is FAILED; another run that does not complete is a finding of the
        reproduction, said as such."""
        at = "" if self.failed_at_s is None else f" at t = {self.failed_at_s:.3f} s"
        status = "ok" if self.ok else (f"FAILED{at}" if self.spec.main else f"did not complete{at} (a finding)")
        return (f"[{index:>2}/{total}] {self.spec.label:<{width}} {self.n_steps:>5} steps {self.wall_s:6.2f} s  "
                f"{status}")


def run_by_id(records: Sequence[RunRecord], run_id: str) -> RunRecord:
    """The record of ``run_id``.

    Raises
    ------
    UnknownOptionError
        No record has that id (the message lists them).
    """
    for r in records:
        if r.spec.id == run_id:
            return r
    raise UnknownOptionError("reproduction run", run_id, [r.spec.id for r in records])


def _plain(value: Any) -> Any:
    """JSON-friendly copy of an option value."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if isinstance(value, complex):
        return [value.real, value.imag]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if callable(value):
        return getattr(value, "__name__", repr(value))
    return repr(value)


def _options_of(controller: Any) -> dict[str, Any]:
    import dataclasses

    opts = getattr(controller, "options", None)
    if opts is None or not dataclasses.is_dataclass(opts):
        return {}
    return {f.name: _plain(getattr(opts, f.name)) for f in dataclasses.fields(opts)}


def _gains_of(controller: Any) -> dict[str, Any]:
    out = {k: _plain(getattr(controller, k)) for k in ("K", "closed_loop_poles") if hasattr(controller, k)}
    numbers = getattr(controller, "condition_numbers", None)  # MPC-DF: conditioning of the QP Hessian
    if callable(numbers):
        out["hessian"] = _plain(numbers())
    return out


def _summary_of(controller: Any) -> str:
    describe = getattr(controller, "describe", None)
    if callable(describe):
        return str(describe())
    return repr(controller)


def execute(
    specs: Sequence[RunSpec] = DEFAULT_RUNS,
    *,
    duration: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[RunRecord, ...]:
    """Run every spec on the paper's scenario and compute its metrics.

    Parameters
    ----------
    specs : sequence of RunSpec
        The runs (ids must be unique).
    duration : float, optional
        Simulated time [s]; None: the scenario's 14 s. Must be a whole number of sample times.
    progress : callable, optional
        Called with one line per finished run (name, steps, wall time, status).

    Returns
    -------
    tuple of RunRecord
        In the order of ``specs``. Failures are recorded, not raised.

    Raises
    ------
    ConfigurationError
        Duplicate ids, or a duration that is not a positive whole number of sample times.
    """
    from flatmpc.experiment import Experiment
    from flatmpc.model_loader import load_model

    ids = [s.id for s in specs]
    if len(set(ids)) != len(ids):
        raise ConfigurationError(f"reproduce: run ids must be unique, received {ids}.")
    loaded = load_model(MODEL)
    if loaded.scenario is None:
        raise ConfigurationError(f"reproduce: model {MODEL!r} defines no scenario(); the paper's settings live there.")
    _check_duration(duration, loaded.scenario.Ts)
    experiments: dict[tuple[str | None, str, str | None], Experiment] = {}
    records: list[RunRecord] = []
    for i, spec in enumerate(specs, start=1):
        key = (spec.input_hold, spec.disturbance_derivatives, spec.initial_state)
        if key not in experiments:
            model = loaded
            if spec.initial_state is not None and spec.initial_state != loaded.scenario.initial_state:
                model = replace(loaded, scenario=replace(loaded.scenario, initial_state=spec.initial_state))
            experiments[key] = Experiment.from_model(
                model, duration=duration, input_hold=spec.input_hold,
                disturbance_derivatives=spec.disturbance_derivatives,
            )
        record = _run_one(experiments[key], spec)
        records.append(record)
        if progress is not None:
            progress(record.progress_line(i, len(specs), max(len(sp.label) for sp in specs)))
    return tuple(records)


def _check_duration(duration: float | None, Ts: float) -> None:
    if duration is None:
        return
    d = float(duration)
    n = round(d / Ts) if np.isfinite(d) else 0
    if not (np.isfinite(d) and d > 0 and n >= 1 and abs(n * Ts - d) <= 1e-9 * max(1.0, d)):
        raise ConfigurationError(
            f"reproduce: duration must be a positive whole number of sample times (Ts = {Ts:g} s), received "
            f"{duration!r}. Give e.g. --duration {max(n, 1) * Ts:g}."
        )


def _run_one(exp: Any, spec: RunSpec) -> RunRecord:
    t0 = time.perf_counter()
    controller = None
    hold = exp.options.input_hold
    try:
        controller = exp.make_controller(spec.controller, **dict(spec.overrides))
        hold = exp.options_for(controller).input_hold
        result = exp.run(controller)
        metrics = compute_metrics(result)
    except DivergenceError as exc:
        reraise_interrupt(exc)
        partial = exc.result if isinstance(exc.result, SimulationResult) else None
        return _failed(exp, spec, controller, hold, t0, exc, partial, float(exc.step) * exp.scenario.Ts)
    except FlatMPCError as exc:
        reraise_interrupt(exc)
        return _failed(exp, spec, controller, hold, t0, exc, None, None)
    return RunRecord(
        spec, result, metrics, time.perf_counter() - t0, hold, np.array(exp.x0, dtype=float),
        _summary_of(controller), _options_of(controller), _gains_of(controller),
    )


def _failed(exp: Any, spec: RunSpec, controller: Any, hold: str, t0: float, exc: Exception,
            partial: SimulationResult | None, failed_at: float | None) -> RunRecord:
    return RunRecord(
        spec, partial, None, time.perf_counter() - t0, hold, np.array(exp.x0, dtype=float),
        "" if controller is None else _summary_of(controller),
        {} if controller is None else _options_of(controller),
        {} if controller is None else _gains_of(controller),
        error=f"{type(exc).__name__}: {exc}", failed_at_s=failed_at,
    )

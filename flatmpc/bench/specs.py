"""Bench configurations ("case specs") and the options of a bench run.

Call contract
-------------
A case is a registry controller name with optional overrides, ``NAME[@KEY=VALUE...]``:
``"mpc-df"``, ``"mpc-df@solver=daqp"``, ``"mpc-df@solver=qpsolvers:osqp"``,
``"mpc-df@fast_mode=buffer"``, ``"nmpc-sqp@max_sqp_iter=3"``. Values are read as ``true``/``false``,
``none``, int, float, else string. Most keys are keyword arguments of the controller's factory;
the *row keys* (:data:`ROW_KEYS`) say under which experiment the row runs instead:

``scenario=NAME``
    A named scenario of the model file (its ``scenarios()`` mapping, e.g. the quarter car's
    ``highway_bump``; ``default`` is ``scenario()``) instead of the bench's scenario
    (:attr:`BenchOptions.scenario`, ``--scenario``; else the model's ``COMMAND_SCENARIOS["bench"]``,
    else ``scenario()``).
``road=NAME``
    Another road for this row (:func:`flatmpc.roads.resolve_road`; default the bench's road).
``hold=zoh|inner_loop``
    The plant's input hold for this row (default :data:`flatmpc.compare.DEFAULT_INPUT_HOLD`, the
    same default as ``flatmpc compare``). Under ``inner_loop`` the plant evaluates the flat
    controller's input map at every integration stage; the bench times those evaluations and
    reports them as part of the controller's per-step cost (:mod:`flatmpc.bench.runner`).
``estimator=ekf|ukf``
    The row's controller reads the estimator's estimate from the model's declared sensors
    (:mod:`flatmpc.estimation`) instead of the plant's state and road; the estimator's own time
    per step is reported apart (``est us``, JSON ``estimator_step_time_s``), not in the step time.
``box=binding``
    MPC-DF's v limits scaled until the box is active on at least half of the closed-loop steps
    (:func:`flatmpc.bench.qp_cases.binding_bounds`, derived once per experiment and horizon from
    the default backend, and shared by every backend of the same row group). Where no limits
    reach that share without the loop diverging, the row runs with the most binding limits found
    and its check fails ("not binding").

``"quick"`` (the default of :func:`flatmpc.bench.run_bench` and ``flatmpc bench``) expands to
:func:`quick_specs`, a few rows that a user runs in about a minute: the default MPC-DF, its
pure-Python mode and DAQP at every step, NMPC-IPOPT, DF-FF and passive.
``"suite"`` (the project's recorded benchmark, ``benchmarks/bench_controllers.py``) expands to
:func:`suite_specs`, followed by the rows that the targets need on their own
scenario when the bench runs another one (:func:`flatmpc.bench.targets.target_specs`; the quarter
car's targets are stated for ``default``, its bench scenario is ``highway_bump``).
:func:`reference_spec` names the configuration a case
is checked against (:mod:`flatmpc.bench.checks`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError

__all__ = ["PROBLEM_KEYS", "ROW_KEYS", "SETS", "BenchOptions", "CaseSpec", "expand_specs", "quick_specs",
           "reference_spec", "suite_specs"]

ROW_KEYS: tuple[str, ...] = ("scenario", "road", "hold", "box", "estimator")
"""Override keys that select the row's experiment and are not passed to the controller's factory."""
_HOLDS = ("zoh", "inner_loop")
_BOXES = ("binding",)
SETS: tuple[str, ...] = ("quick", "suite")
"""Names that expand to a set of rows: ``quick`` (:func:`quick_specs`), ``suite`` (:func:`suite_specs`)."""

_IMPLEMENTATION_KEYS: dict[str, frozenset[str]] = {
    "mpc-df": frozenset({"solver", "fast_mode", "eps_abs", "eps_rel", "max_iter", "warm_start", "box_as_rows",
                         "scaling", "hessian_update_tol", "unconstrained_fast_path", "profile"}),
    "dfff": frozenset({"fast_mode"}),
    "nmpc-ipopt": frozenset({"tol", "max_iter", "warm_start", "solver_options"}),
    "nmpc-sqp": frozenset({"solver", "qpsol", "max_sqp_iter", "sqp_tol", "qp_tol", "warm_start", "feasibility_tol",
                           "rti_feasibility_tol", "solver_options", "max_iter", "tol"}),
}
"""Options that change how a controller computes its answer but not the answer itself."""
_IMPLEMENTATION_KEYS["mpc-df-preview"] = _IMPLEMENTATION_KEYS["mpc-df"]
PROBLEM_KEYS: tuple[str, ...] = ("Np", "Ts", "Q", "R", "terminal", "reference", "soft_penalty")
"""Options that define the optimal-control problem itself, shared by MPC-DF and NMPC: a row's speed-up is
taken against the NMPC-IPOPT row with the same values (:mod:`flatmpc.bench.runner`)."""
_CROSS_REFERENCE = {"nmpc-sqp": "nmpc-ipopt"}
"""Controllers whose reference is another controller solving the same problem."""

# ---------------------------------------------------------------------------- case specs
def _parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text.strip()


def _render_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "none"
    return repr(v) if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class CaseSpec:
    """One benchmarked configuration: a registry controller and factory overrides.

    Parameters
    ----------
    controller : str
        Registry name (:func:`flatmpc.controllers.registry.controller_names`).
    overrides : tuple of (str, value) pairs
        Keyword arguments of the controller's factory (fields of its options dataclass), kept
        sorted by name so that equal configurations have equal labels.
    """

    controller: str
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        from flatmpc.controllers.registry import controller_names

        if self.controller not in controller_names():
            raise UnknownOptionError("controller", self.controller, controller_names(),
                                     hint="Write a case as NAME or NAME@KEY=VALUE, e.g. mpc-df@solver=daqp.")
        ov = tuple(sorted((str(k), v) for k, v in dict(self.overrides).items()))
        object.__setattr__(self, "overrides", ov)
        row = dict(ov)
        if "hold" in row and row["hold"] not in _HOLDS:
            raise UnknownOptionError("bench row hold", str(row["hold"]), _HOLDS)
        if "estimator" in row and row["estimator"] not in ("ekf", "ukf"):
            raise UnknownOptionError("bench row estimator", str(row["estimator"]), ("ekf", "ukf"))
        if "box" in row:
            if row["box"] not in _BOXES:
                raise UnknownOptionError("bench row box", str(row["box"]), _BOXES)
            if not self.controller.startswith("mpc-df"):
                raise ConfigurationError(f"bench case {self.label!r}: box=binding applies to MPC-DF rows only.")
            if "v_min" in row or "v_max" in row:
                raise ConfigurationError(f"bench case {self.label!r}: box=binding sets v_min/v_max; drop them.")
        for key in ("scenario", "road"):
            if key in row and not (isinstance(row[key], str) and row[key].strip()):
                raise ConfigurationError(f"bench case {self.label!r}: {key} must be a name, received {row[key]!r}.")

    @classmethod
    def parse(cls, text: str) -> CaseSpec:
        """``"NAME[@KEY=VALUE...]"`` (see the module docstring)."""
        name, *items = [p.strip() for p in str(text).split("@")]
        ov: dict[str, Any] = {}
        for it in items:
            key, sep, value = it.partition("=")
            if not sep or not key.strip():
                raise ConfigurationError(
                    f"bench case {text!r}: expected NAME@KEY=VALUE, received the part {it!r}. "
                    "Example: mpc-df@solver=daqp@fast_mode=buffer."
                )
            if key.strip() in ov:
                raise ConfigurationError(f"bench case {text!r}: option {key.strip()!r} given twice.")
            ov[key.strip()] = _parse_value(value)
        return cls(name, tuple(ov.items()))

    @property
    def label(self) -> str:
        """``"NAME@KEY=VALUE..."`` with the overrides sorted (the case's name in tables and JSON)."""
        return "@".join([self.controller, *(f"{k}={_render_value(v)}" for k, v in self.overrides)])

    @property
    def kwargs(self) -> dict[str, Any]:
        """The overrides that are factory keyword arguments (every key but the row keys)."""
        return {k: v for k, v in self.overrides if k not in ROW_KEYS}

    @property
    def row(self) -> dict[str, Any]:
        """The row keys given (``scenario``, ``road``, ``hold``, ``box``, ``estimator``; module docstring)."""
        return {k: v for k, v in self.overrides if k in ROW_KEYS}

    def with_overrides(self, **changes: Any) -> CaseSpec:
        """A copy with some overrides added or replaced."""
        return CaseSpec(self.controller, tuple({**dict(self.overrides), **changes}.items()))


def option_fields(controller: str) -> frozenset[str]:
    """Fields of a controller's options dataclass (empty when it has none we know of)."""
    import dataclasses

    if controller.startswith("mpc-df"):
        from flatmpc.controllers.mpc_df import MPCDFOptions

        return frozenset(f.name for f in dataclasses.fields(MPCDFOptions))
    return frozenset()


def suite_specs() -> tuple[list[CaseSpec], list[tuple[str, str]]]:
    """The default suite on this machine, and the ``(label, reason)`` of what it skipped.

    * ``mpc-df`` as configured by default, and with FastFunction ``compiled`` and ``buffer``
      ("pure-Python") mode;
    * the default's step in Python: ``mpc-df@engine=python`` and ``mpc-df@box=binding@engine=python``
      (the same backend; the default runs its step in C where it can, :mod:`flatmpc.controllers.mpc_df.c_engine`);
    * the backends on the QP path: ``mpc-df@solver=<name>`` for flatmpc's box QP, ProxSuite direct, DAQP direct
      and every installed qpsolvers backend, each with ``unconstrained_fast_path=false`` when
      MPC-DF has that option (the backend then solves at every step), plus DAQP in buffer mode;
    * the backends where the box binds: ``mpc-df@box=binding`` (default backend) and
      ``mpc-df@box=binding@solver=<name>`` for every other backend above: the box is active on at
      least half of the steps (checked per row), the controller as configured otherwise;
    * the inner-loop hold: ``mpc-df@hold=inner_loop`` and ``dfff@hold=inner_loop``, the plant's
      input-map evaluations timed into the step (:mod:`flatmpc.bench.runner`);
    * ``nmpc-ipopt``, ``nmpc-sqp``, ``dfff`` and ``passive`` (the floor: what the simulator's
      call of a controller that does nothing costs).

    The compiled-mode case is skipped when no C compiler is found (the reason says so).
    """
    import dataclasses

    from flatmpc.compiled.codegen import find_compiler
    from flatmpc.controllers.mpc_df import MPCDFOptions
    from flatmpc.qp import installed_qpsolvers

    fields = option_fields("mpc-df")
    default_solver = next(f.default for f in dataclasses.fields(MPCDFOptions) if f.name == "solver")
    compiler, reason = find_compiler()
    skipped: list[tuple[str, str]] = []
    specs = [CaseSpec("mpc-df")]
    if compiler is None:
        skipped.append(("mpc-df@fast_mode=compiled", f"compiled FastFunction mode needs a C compiler: {reason}"))
    else:
        specs.append(CaseSpec("mpc-df", (("fast_mode", "compiled"),)))
    specs.append(CaseSpec("mpc-df", (("fast_mode", "buffer"),)))
    every_step: dict[str, Any] = {"unconstrained_fast_path": False} if "unconstrained_fast_path" in fields else {}
    backends = ["boxqp", "proxsuite", "daqp", *(f"qpsolvers:{b}" for b in installed_qpsolvers())]
    if compiler is None:
        skipped.append(("mpc-df@solver=boxqp", f"flatmpc's box QP is C compiled on this machine: {reason}"))
        backends.remove("boxqp")
    for b in backends:
        specs.append(CaseSpec("mpc-df", tuple({"solver": b, **every_step}.items())))
    specs.append(CaseSpec("mpc-df", tuple({"solver": "daqp", "fast_mode": "buffer", **every_step}.items())))
    specs.append(CaseSpec("mpc-df", (("box", "binding"),)))
    if compiler is not None:  # the default's step in Python (same backend): what the C engine saves
        specs += [CaseSpec("mpc-df", (("engine", "python"),)),
                  CaseSpec("mpc-df", (("box", "binding"), ("engine", "python")))]
    specs += [CaseSpec("mpc-df", (("box", "binding"), ("solver", b))) for b in backends if b != default_solver]
    specs += [CaseSpec("mpc-df", (("hold", "inner_loop"),)), CaseSpec("dfff", (("hold", "inner_loop"),))]
    specs += [CaseSpec("nmpc-ipopt"), CaseSpec("nmpc-sqp"), CaseSpec("dfff"), CaseSpec("passive")]
    out: list[CaseSpec] = []
    for sp in specs:  # without the fast-path option, solver=<default> is the default mpc-df
        if sp.label not in {o.label for o in out} and not (sp.controller == "mpc-df" and sp.kwargs == {
                "solver": default_solver}):
            out.append(sp)
    return out, skipped


def quick_specs() -> tuple[list[CaseSpec], list[tuple[str, str]]]:
    """The default set, and the ``(label, reason)`` of what it skipped on this machine.

    ``mpc-df`` as configured by default, ``mpc-df@fast_mode=buffer`` (its pure-Python mode),
    ``mpc-df@solver=daqp@unconstrained_fast_path=false`` (a QP at every step, checked against the
    default), ``nmpc-ipopt``, ``dfff`` and ``passive``: each row a few seconds on a bundled model.
    """
    fields = option_fields("mpc-df")
    every_step: dict[str, Any] = {"unconstrained_fast_path": False} if "unconstrained_fast_path" in fields else {}
    specs = [CaseSpec("mpc-df"), CaseSpec("mpc-df", (("fast_mode", "buffer"),)),
             CaseSpec("mpc-df", tuple({"solver": "daqp", **every_step}.items())),
             CaseSpec("nmpc-ipopt"), CaseSpec("dfff"), CaseSpec("passive")]
    return specs, []


def expand_specs(controllers: str | Sequence[str | CaseSpec],
                 suite_extra: Sequence[CaseSpec] = ()) -> tuple[list[CaseSpec], list[tuple[str, str]]]:
    """Case specs from names (``"quick"`` and ``"suite"`` expand; a comma-separated string is split).

    ``suite_extra`` is appended when ``"suite"`` is among the names, each spec only if no other
    case has its label (the target rows of :func:`flatmpc.bench.targets.target_specs`).

    Raises
    ------
    UnknownOptionError
        An unknown controller name.
    ConfigurationError
        No cases, a malformed spec, or the same configuration twice.
    """
    items: list[str | CaseSpec] = (
        [p for p in controllers.split(",") if p.strip()] if isinstance(controllers, str) else list(controllers)
    )
    specs: list[CaseSpec] = []
    skipped: list[tuple[str, str]] = []
    for it in items:
        if isinstance(it, CaseSpec):
            specs.append(it)
        elif it.strip() in SETS:
            s, k = (suite_specs if it.strip() == "suite" else quick_specs)()
            specs += [x for x in s if x.label not in {y.label for y in specs}]
            skipped += k
        else:
            specs.append(CaseSpec.parse(it))
    if any(isinstance(it, str) and it.strip() == "suite" for it in items):
        specs += [x for x in suite_extra if x.label not in {y.label for y in specs}]
    if not specs:
        raise ConfigurationError("bench: no controllers given. Name at least one, e.g. 'mpc-df,passive', or 'quick' "
                                 "or 'suite'.")
    labels = [s.label for s in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigurationError(f"bench: each configuration once, received {dup} more than once. Remove the repeats.")
    return specs, skipped


def reference_spec(spec: CaseSpec) -> tuple[CaseSpec, str]:
    """The reference configuration of a case and the name of its tolerance option.

    Returns ``(reference, "backend_rtol" | "sqp_rtol" | "repeat_rtol")``; a case that is its own
    reference gets ``"repeat_rtol"`` (module docstring).
    """
    keys = _IMPLEMENTATION_KEYS.get(spec.controller, frozenset())
    kept = tuple((k, v) for k, v in spec.overrides if k not in keys)
    if spec.controller in _CROSS_REFERENCE:
        return CaseSpec(_CROSS_REFERENCE[spec.controller], kept), "sqp_rtol"
    ref = CaseSpec(spec.controller, kept)
    return (spec, "repeat_rtol") if ref == spec else (ref, "backend_rtol")

# ---------------------------------------------------------------------------- options
def _check_positive_int(name: str, v: Any, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ConfigurationError(f"BenchOptions.{name} must be an integer >= {minimum}, received {v!r}.")
    return int(v)


def _check_tol(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
        raise ConfigurationError(f"BenchOptions.{name} must be a finite number >= 0, received {v!r}.")
    return float(v)


@dataclass(frozen=True)
class BenchOptions:
    """Options of :func:`run_bench` (validated here).

    Parameters
    ----------
    model : str or pathlib.Path
        Bundled model name or model file.
    road : str or None
        Road name (None: the scenario's).
    steps : int or None
        Closed-loop steps per run (None: the scenario's duration / Ts).
    repeat : int
        Timed runs per case (>= 1), on top of the instrumented run 0.
    warmup : int
        Steps dropped at the start of every timed run (>= 0, < steps). Default 0: whole runs are
        timed, the transient (where limits bind) included; run 0 (untimed for the statistics)
        already takes every first-use cost (compiles, caches).
    deadline : float or None
        Real-time deadline per step [s] for the over-deadline share (None: the sample time Ts).
    backend_rtol : float
        Tolerance against the reference configuration (and an external reference) [relative].
    sqp_rtol : float
        Tolerance of NMPC-SQP against NMPC-IPOPT [relative]; measured 3e-10 on the paper
        scenario (one real-time iteration per step follows the converged solution closely).
    repeat_rtol : float
        Tolerance of every timed repeat against run 0 [relative to each unit's scale]; 1e-6
        admits an iterative solver's run-to-run noise (ProxSuite: ~1e-11 in v, ~5e-8 of the
        metre scale on the 4e-8 m tire deflection) and nothing larger.
    floor_fraction : float
        Figures smaller than this fraction of the largest figure of their unit are compared on
        that scale (module docstring) [-].
    silence_backends : bool
        Send the process's stdout (file descriptor 1) to /dev/null while the closed loops run:
        some backends print from C every step (OSQP's polishing note), which would flood the
        output and time a terminal's write instead of the solve.
    input_hold : {"zoh", "inner_loop"} or None
        The plant's input hold of rows without ``hold=`` (None: the default of ``flatmpc compare``,
        :data:`flatmpc.compare.DEFAULT_INPUT_HOLD`, so the two commands time the same thing).
    box_share : float
        ``box=binding`` rows: the share of steps (0..1) with the box active that the limits are
        chosen for and that the row's check requires [-].
    scenario : str or None
        A named scenario of the model file (``scenarios()``; ``"default"`` is ``scenario()``) for
        the rows without ``scenario=`` (None: the model's ``COMMAND_SCENARIOS["bench"]``, else
        ``scenario()``). Checked against the model here (:meth:`LoadedModel.select_scenario`).
    row_budget : float or None
        Wall time one closed-loop run of a row may take [s] (None: no limit). A row whose run goes
        over it is stopped there and skipped with the reason (its step time and how far it got),
        and a row gets only as many timed runs (at least one) as fit in the budget beside its
        run 0, so that one slow configuration cannot hold up the others.
    """

    model: str | Path = "quarter_car"
    road: str | None = None
    steps: int | None = None
    repeat: int = 3
    warmup: int = 0
    deadline: float | None = None
    backend_rtol: float = 1e-4
    sqp_rtol: float = 1e-3
    repeat_rtol: float = 1e-6
    floor_fraction: float = 1e-2
    silence_backends: bool = True
    input_hold: str | None = None
    box_share: float = 0.5
    scenario: str | None = None
    row_budget: float | None = None

    def __post_init__(self) -> None:
        from flatmpc.compare import DEFAULT_INPUT_HOLD

        hold = DEFAULT_INPUT_HOLD if self.input_hold is None else self.input_hold
        if hold not in _HOLDS:
            raise UnknownOptionError("bench input hold", str(hold), _HOLDS)
        object.__setattr__(self, "input_hold", hold)
        b = self.box_share
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not 0.0 < b < 1.0:
            raise ConfigurationError(f"BenchOptions.box_share must lie in (0, 1), received {b!r}.")
        if self.steps is not None:
            object.__setattr__(self, "steps", _check_positive_int("steps", self.steps, 2))
        object.__setattr__(self, "repeat", _check_positive_int("repeat", self.repeat, 1))
        object.__setattr__(self, "warmup", _check_positive_int("warmup", self.warmup, 0))
        if self.steps is not None and self.warmup >= self.steps:
            raise ConfigurationError(
                f"BenchOptions: warmup ({self.warmup} steps) must be below steps ({self.steps}); lower --warmup."
            )
        if self.deadline is not None:
            d = self.deadline
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not (math.isfinite(d) and d > 0):
                raise ConfigurationError(f"BenchOptions.deadline must be a finite time > 0 [s], received {d!r}.")
            object.__setattr__(self, "deadline", float(d))
        if self.row_budget is not None:
            r = self.row_budget
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not (math.isfinite(r) and r > 0):
                raise ConfigurationError(
                    f"BenchOptions.row_budget must be a finite time > 0 [s] or None, received {r!r}."
                )
            object.__setattr__(self, "row_budget", float(r))
        for name in ("backend_rtol", "sqp_rtol", "repeat_rtol", "floor_fraction"):
            object.__setattr__(self, name, _check_tol(name, getattr(self, name)))
        if self.road is not None and not isinstance(self.road, str):
            raise ConfigurationError(f"BenchOptions.road must be a road name or None, received {self.road!r}.")
        if not isinstance(self.silence_backends, bool):
            raise ConfigurationError(
                f"BenchOptions.silence_backends must be True or False, received {self.silence_backends!r}."
            )
        if self.scenario is not None:
            if not (isinstance(self.scenario, str) and self.scenario.strip()):
                raise ConfigurationError(
                    f"BenchOptions.scenario must be a scenario name or None, received {self.scenario!r}."
                )
            from flatmpc.model_loader import load_model

            load_model(self.model).select_scenario(self.scenario)  # UnknownOptionError listing the names

    def tolerance(self, which: str) -> float:
        """The tolerance named by :func:`reference_spec` [relative]."""
        return float(getattr(self, which))

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}

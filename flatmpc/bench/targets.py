"""The performance targets, evaluated on a bench report."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flatmpc.bench.report import BenchReport, CaseResult
    from flatmpc.bench.specs import CaseSpec

__all__ = ["DEFAULT_TARGETS", "STEP_TARGETS", "Target", "TargetResult", "evaluate_targets", "target_specs"]


@dataclass(frozen=True)
class Target:
    """A performance target, stated for one scenario of the model.

    Attributes
    ----------
    name : str
        What is measured.
    quantity : {"median", "p99", "pure_python_median", "speedup"}
        The figure: whole-step median or p99 [s] of the fastest passing MPC-DF configuration,
        the median of the fastest passing buffer-mode one, or the fastest one's speed-up [-].
    limit : float
        Upper limit [s] (times) or lower limit [-] (speed-up).
    rows : tuple of str
        When given, the target is measured on the first of these row labels that the report
        holds and that passed (not on the fastest configuration).
    models : tuple of str
        When given, the target is stated for these models only (n/a on a report of another one).
    backend : str or None
        When given, a row counts only if its QP backend (``CaseResult.backend``) starts with it.
    scenario : str or None
        The model's named scenario the target is stated for (``"default"``: ``scenario()``, the
        quarter car's paper scenario). A row counts only if it ran on that scenario (the report's
        scenario, or the row's ``scenario=``) with the scenario's own road (no ``--road`` or
        ``road=``); the labels in ``rows`` then match with or without ``@scenario=NAME``.
        None: any row.
    """

    name: str
    quantity: str
    limit: float
    rows: tuple[str, ...] = ()
    models: tuple[str, ...] = ()
    backend: str | None = None
    scenario: str | None = None

    def __post_init__(self) -> None:
        from flatmpc.errors import ConfigurationError, UnknownOptionError

        quantities = ("median", "p99", "pure_python_median", "speedup")
        if self.quantity not in quantities:
            raise UnknownOptionError("target quantity", self.quantity, quantities)
        if not (isinstance(self.limit, (int, float)) and self.limit > 0):
            raise ConfigurationError(f"Target {self.name!r}: limit must be a number > 0, received {self.limit!r}.")
        if self.scenario is not None and not (isinstance(self.scenario, str) and self.scenario.strip()):
            raise ConfigurationError(f"Target {self.name!r}: scenario must be a name or None, received "
                                     f"{self.scenario!r}.")


_PAPER = "default"
"""The quarter car's paper scenario: its ``scenario()``, listed as ``"default"`` (:mod:`flatmpc.model_loader`)."""

DEFAULT_TARGETS: tuple[Target, ...] = (
    Target("MPC-DF whole step, fastest configuration: median <= 10 us", "median", 10e-6, scenario=_PAPER),
    Target("MPC-DF whole step, fastest configuration: p99 <= 30 us", "p99", 30e-6, scenario=_PAPER),
    Target("MPC-DF pure-Python (buffer) mode: median <= 40 us", "pure_python_median", 40e-6, scenario=_PAPER),
    Target("MPC-DF >= 300x faster than NMPC-IPOPT (median step, same run)", "speedup", 300.0, scenario=_PAPER),
)
"""The whole-step targets, stated for the paper scenario (quarter car, paper road): measured on the
rows that ran on the model's ``default`` scenario (on another model, its ``scenario()``, with a
note that it is not the paper scenario)."""

STEP_TARGETS: tuple[Target, ...] = (
    Target("Quarter car unconstrained (mpc-df): median <= 3 us", "median", 3e-6, ("mpc-df",), ("quarter_car",),
           scenario=_PAPER),
    Target("Quarter car, box active >= 50 %, default backend: median <= 8 us", "median", 8e-6,
           ("mpc-df@box=binding",), ("quarter_car",), scenario=_PAPER),
    Target("Quarter car, box active >= 50 %, default backend: p99 <= 15 us", "p99", 15e-6,
           ("mpc-df@box=binding",), ("quarter_car",), scenario=_PAPER),
    Target("Quarter car, box active >= 50 %, ProxSuite: median <= 12 us", "median", 12e-6,
           ("mpc-df@box=binding@solver=proxsuite", "mpc-df@box=binding"), ("quarter_car",), "proxsuite",
           scenario=_PAPER),
    Target("Nonlinear model MPC-DF (Np = 5): median <= 8 us", "median", 8e-6, ("mpc-df@Np=5", "mpc-df"),
           ("flexible_joint", "two_link_arm"), scenario=_PAPER),
    Target("Nonlinear model MPC-DF (Np = 5): p99 <= 20 us", "p99", 20e-6, ("mpc-df@Np=5", "mpc-df"),
           ("flexible_joint", "two_link_arm"), scenario=_PAPER),
)
"""The per-configuration step targets that a controller bench measures, each stated for the model's
``default`` scenario (the quarter car's paper scenario, Np = 5, unconstrained fast path, where
``box=binding`` makes the v box bind; the nonlinear models' ``scenario()``). On the quarter car
``flatmpc bench`` runs ``highway_bump`` (with actuator and travel limits), so its suite adds the
rows ``mpc-df@scenario=default``, ``mpc-df@scenario=default@box=binding``, ... that these targets
are measured on (:func:`target_specs`). The nonlinear models' targets use the row ``mpc-df@Np=5``,
else ``mpc-df`` at the scenario's Np, and say which; the Np = 200 targets are the scaling study's
and ``bench_qp_box.py``'s. For the ProxSuite row, ``mpc-df@box=binding`` counts only while its
backend is ProxSuite; the row used is reported."""

DEFAULT_TARGETS = DEFAULT_TARGETS + STEP_TARGETS


@dataclass(frozen=True)
class TargetResult:
    """One target evaluated on a report.

    Attributes
    ----------
    target : Target
        The target.
    value : float or None
        The measured figure (None when the report lacks the configurations it needs).
    row : str or None
        Label of the configuration it was measured on.
    met : bool or None
        Whether it is met (None when not measured).
    factor : float or None
        value / limit for times, limit / value for the speed-up: <= 1 met, > 1 missed by that factor.
    note : str
        What it was measured on or why not.
    """

    target: Target
    value: float | None
    row: str | None
    met: bool | None
    factor: float | None
    note: str

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {"name": self.target.name, "quantity": self.target.quantity, "limit": self.target.limit,
                "value": self.value, "row": self.row, "met": self.met, "factor": self.factor, "note": self.note}

    def line(self) -> str:
        """One line for the table."""
        if self.value is None:
            return f"  [n/a ] {self.target.name}: {self.note}"
        speed = self.target.quantity == "speedup"
        val = f"{self.value:.0f}x" if speed else f"{1e6 * self.value:.2f} us"
        how = "met" if self.met else "MISSED"
        by = (f"{self.factor:.2f}x of the limit" if self.met else f"by a factor {self.factor:.2f}")
        return f"  [{'ok' if self.met else 'MISS':<4}] {self.target.name}: {val} ({self.row}); {how}, {by}"



def _applies(t: Target, model: str) -> bool:
    return not t.models or model in t.models


def _on_scenario(r: CaseResult, t: Target, own_road: bool) -> bool:
    """Whether a row ran on the target's scenario with its own road."""
    return t.scenario is None or (r.scenario == t.scenario and own_road and "road" not in r.spec.row)


def _base_label(r: CaseResult) -> str:
    """The row's label without ``scenario=`` (how a target names it)."""
    from flatmpc.bench.specs import CaseSpec

    return CaseSpec(r.spec.controller, tuple((k, v) for k, v in r.spec.overrides if k != "scenario")).label


def _with_scenario(label: str, scenario: str | None) -> str:
    """``label`` with ``scenario=`` added (the canonical label, overrides sorted)."""
    from flatmpc.bench.specs import CaseSpec

    return label if scenario is None else CaseSpec.parse(f"{label}@scenario={scenario}").label


def target_specs(targets: Sequence[Target], model: str, scenario: str | None,
                 available: Sequence[str]) -> list[CaseSpec]:
    """The rows the targets need on their own scenario when the bench runs another one.

    Parameters
    ----------
    targets : sequence of Target
        The targets of the run.
    model : str
        The model's name (targets stated for other models need nothing).
    scenario : str or None
        The scenario the bench runs (its report's).
    available : sequence of str
        The model's scenario names (a target's scenario the model does not have needs nothing).

    Returns
    -------
    list of CaseSpec
        ``<row>@scenario=<its scenario>`` for each target's first named row, else ``mpc-df`` (and
        ``mpc-df@fast_mode=buffer`` for the buffer-mode median, ``nmpc-ipopt`` for the speed-up),
        each once, in the targets' order.
    """
    from flatmpc.bench.specs import CaseSpec

    out: list[CaseSpec] = []
    for t in targets:
        if not _applies(t, model) or t.scenario is None or t.scenario == scenario or t.scenario not in available:
            continue
        if t.rows:
            labels = [t.rows[0]]
        else:
            labels = {"pure_python_median": ["mpc-df@fast_mode=buffer"],
                      "speedup": ["mpc-df", "nmpc-ipopt"]}.get(t.quantity, ["mpc-df"])
        for lab in labels:
            sp = CaseSpec.parse(_with_scenario(lab, t.scenario))
            if sp.label not in {o.label for o in out}:
                out.append(sp)
    return out


def evaluate_targets(report: BenchReport, targets: Sequence[Target] = DEFAULT_TARGETS) -> tuple[TargetResult, ...]:
    """Evaluate targets on a report's passing MPC-DF configurations (see :class:`Target`).

    A target with a ``scenario`` is measured only on rows that ran on it (``CaseResult.scenario``)
    with its own road; without one it is n/a and the note names the row it needs.
    """
    mpc = [r for r in report.rows if r.spec.controller == "mpc-df" and r.check.passed and r.step.n]
    own_road = report.options.road is None
    paper = report.model == "quarter_car"
    out = []
    for t in targets:
        if not _applies(t, report.model):
            out.append(TargetResult(t, None, None, None, None, f"stated for {', '.join(t.models)}, not {report.model}"))
            continue
        on = [r for r in mpc if _on_scenario(r, t, own_road)]
        where = "" if t.scenario is None else f" on scenario {t.scenario!r}" + (
            "" if own_road else " with its own road (drop --road)")
        if t.rows:
            have: dict[str, CaseResult] = {}
            for r in on:
                have.setdefault(_base_label(r) if t.scenario is not None else r.label, r)
            pool = [have[lab] for lab in t.rows
                    if lab in have and (t.backend is None or str(have[lab].backend).startswith(t.backend))][:1]
            if not pool:
                need = " or ".join(_with_scenario(lab, t.scenario if t.scenario != report.scenario else None)
                                   for lab in t.rows)
                out.append(TargetResult(t, None, None, None, None, f"not measured (needs a passing row {need}{where})"))
                continue
        else:
            pool = [r for r in on if r.fast_mode == "buffer"] if t.quantity == "pure_python_median" else on
        if t.quantity == "speedup":
            pool = [r for r in pool if r.speedup_vs_ipopt is not None]
        if not pool:
            need = {"pure_python_median": "a passing mpc-df configuration in buffer mode",
                    "speedup": "nmpc-ipopt and a passing mpc-df configuration"}.get(t.quantity,
                                                                                     "a passing mpc-df configuration")
            out.append(TargetResult(t, None, None, None, None, f"not measured (needs {need}{where})"))
            continue
        best = min(pool, key=lambda r: r.step.median)
        if t.quantity == "speedup":
            value = float(best.speedup_vs_ipopt)  # type: ignore[arg-type]
            factor = t.limit / value
        else:
            value = best.step.p99 if t.quantity == "p99" else best.step.median
            factor = value / t.limit
        note = ("the named row" if t.rows else "fastest passing configuration") + where
        if not (paper or t.models):
            note += "; this is not the paper scenario (quarter car)"
        out.append(TargetResult(t, value, best.label, factor <= 1.0, factor, note))
    return tuple(out)

"""The correctness check of every bench row: closed-loop figures against a reference run.

Correctness check (per case, :class:`CorrectnessCheck`)
-------------------------------------------------------
The *figures* of a run are the peak and RMS of every performance quantity
(:func:`flatmpc.metrics.compute_metrics`), the ISO 2631 W_k-RMS and the actuator energies. Two
sets of figures agree within ``rtol`` when for every figure ``|a - b| <= rtol * max(|b|,
floor_fraction * U)``, U the largest reference figure of the same unit (so a quantity that is
~0 under one controller, e.g. a 4e-8 m tire deflection, is compared on the scale of its unit
and not on its own noise). A case passes when

* every timed repeat agrees with run 0 within ``repeat_rtol`` (reproducible: bitwise for DAQP and
  the unconstrained path; ProxSuite, an iterative solver whose fresh workspaces differ at ~1e-11
  in v through the memory alignment of its vectorised sums, reproduces to its tolerance);
* it agrees with its reference run within the reference tolerance: an MPC-DF case with the
  same controller and the same non-numerical options but the default backend (FastFunction
  ``auto``, default tolerances and scaling; ``backend_rtol``), NMPC-SQP with NMPC-IPOPT
  (``sqp_rtol``), DF-FF and NMPC-IPOPT with their own defaults when an implementation option is
  overridden (``backend_rtol``); other cases are their own reference (repeat check only). The
  row keys (scenario, hold, box) are kept, so the reference runs the same experiment. A
  reference not among the cases is run once, untimed;
* it has no more fallback steps than its reference, fell back on at most ``FALLBACK_FAIL_SHARE``
  (half) of run 0's steps, and did not diverge;
* a ``box=binding`` row has its box active on at least half of the steps (``"not binding"``);
* when an external ``reference`` (a JSON written by :meth:`BenchReport.write_json` on the same
  scenario) holds the case's label, it agrees with the recorded figures within ``backend_rtol``.

A failing case is still timed and reported (marked FAILED), and :attr:`BenchReport.passed` is
False; ``flatmpc bench`` then exits 1.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.bench.specs import BenchOptions, CaseSpec
from flatmpc.errors import ConfigurationError

SCHEMA = "flatmpc-bench/1"
"""``schema`` field of :meth:`~flatmpc.bench.report.BenchReport.as_dict` (bumped on an incompatible change),
required of a reference file."""

FALLBACK_FAIL_SHARE = 0.5
"""Largest share of run 0's steps that may fall back: beyond half, most applied inputs are the fallback's
(a shifted older plan, a safe input), so the row's step times and figures describe the fallback and not
the controller's solve, whatever its reference does. A row of a set is skipped at the same share
(:mod:`flatmpc.bench.runner`). ``flatmpc compare`` warns from 10 % on: a warning about the closed loop's
quality, where this is whether the row measured the controller at all."""

__all__ = ["FALLBACK_FAIL_SHARE", "SCHEMA", "CorrectnessCheck", "FigureComparison", "check_case",
           "closed_loop_figures", "compare_figures", "load_reference"]

# ---------------------------------------------------------------------------- figures
def closed_loop_figures(result: Any) -> tuple[dict[str, float], dict[str, str]]:
    """The figures the correctness check compares, and their units.

    Peak and RMS of every performance quantity (``<quantity>.peak``, ``<quantity>.rms``), the
    W_k-weighted RMS of the comfort quantity (``comfort.wk_rms``) and the actuator energies
    (``actuator_energy``, ``actuator_positive_energy`` [J]) of
    :func:`flatmpc.metrics.compute_metrics` over the whole run. A model without named quantities
    (so none of those) is checked on the peak and RMS of its states and inputs instead
    (``state.<name>.peak``, ``input.<name>.rms``...), so that its rows are not "no figures".
    """
    from flatmpc.metrics import compute_metrics

    m = compute_metrics(result)
    vals: dict[str, float] = {}
    units: dict[str, str] = {}
    for s in m.quantities:
        for kind in ("peak", "rms"):
            vals[f"{s.name}.{kind}"] = float(getattr(s, kind))
            units[f"{s.name}.{kind}"] = s.unit
    if m.comfort_quantity is not None and m.comfort_wk_rms is not None:
        vals["comfort.wk_rms"] = float(m.comfort_wk_rms)
        units["comfort.wk_rms"] = next((s.unit for s in m.quantities if s.name == m.comfort_quantity), "")
    if m.actuator_energy is not None and m.actuator_positive_energy is not None:
        vals["actuator_energy"] = float(m.actuator_energy)
        vals["actuator_positive_energy"] = float(m.actuator_positive_energy)
        units["actuator_energy"] = units["actuator_positive_energy"] = "J"
    if not vals and result.n_steps:
        for kind, names, data in (("state", result.state_names, result.x), ("input", result.input_names, result.u)):
            arr = np.asarray(data, dtype=float)
            for j, name in enumerate(names):
                col = arr[:, j]
                vals[f"{kind}.{name}.peak"] = float(np.max(np.abs(col)))
                vals[f"{kind}.{name}.rms"] = float(np.sqrt(np.mean(col**2)))
                units[f"{kind}.{name}.peak"] = units[f"{kind}.{name}.rms"] = ""  # no units in the result
    return vals, units


@dataclass(frozen=True)
class FigureComparison:
    """Outcome of :func:`compare_figures`.

    Attributes
    ----------
    max_diff : float
        ``max |a - b| / max(|b|, floor_fraction * U)`` over the figures [relative] (inf when a
        figure is missing or non-finite).
    worst : str or None
        The figure where it occurs.
    passed : bool
        ``max_diff <= rtol``.
    message : str
        Empty when passed, else what differs.
    """

    max_diff: float
    worst: str | None
    passed: bool
    message: str = ""


def compare_figures(got: Mapping[str, float], ref: Mapping[str, float], units: Mapping[str, str], rtol: float,
                    floor_fraction: float) -> FigureComparison:
    """Compare two sets of figures (module docstring); ``units`` maps figure -> unit."""
    missing = sorted(set(ref) ^ set(got))
    if missing:
        return FigureComparison(math.inf, missing[0], False, f"figures present in only one run: {missing[:5]}")
    scale: dict[str, float] = {}
    for k, b in ref.items():
        u = units.get(k, "")
        if math.isfinite(b):
            scale[u] = max(scale.get(u, 0.0), abs(b))
    worst, worst_d = None, 0.0
    for k, b in ref.items():
        a = got[k]
        if not (math.isfinite(a) and math.isfinite(b)):
            d = 0.0 if (a == b or (math.isnan(a) and math.isnan(b))) else math.inf
        else:
            den = max(abs(b), floor_fraction * scale.get(units.get(k, ""), 0.0))
            d = abs(a - b) / den if den > 0 else (0.0 if a == b else math.inf)
        if worst is None or d > worst_d:
            worst, worst_d = k, d
    ok = worst_d <= rtol
    msg = "" if ok else f"{worst}: {got[worst]:.10g} vs {ref[worst]:.10g} (difference {worst_d:.3g} > {rtol:g})"
    return FigureComparison(float(worst_d), worst, ok, msg)


# ---------------------------------------------------------------------------- results
@dataclass(frozen=True)
class CorrectnessCheck:
    """The correctness check of one case (module docstring).

    Attributes
    ----------
    reference : str
        Label of the reference configuration (the case's own label for a repeat-only check).
    rtol : float
        Tolerance against the reference [relative].
    reference_diff, repeat_diff : float
        Largest figure difference against the reference and between repeats [relative].
    worst : str or None
        Figure of the largest reference difference.
    external_diff : float or None
        Largest difference against the external reference file (None when not compared).
    fallback_steps, reference_fallback_steps : int
        Steps with :attr:`StepStatus.FALLBACK` in run 0 of the case and of its reference.
    diverged : bool
        Any run of the case diverged.
    passed : bool
        All of the above within limits.
    messages : tuple of str
        What failed.
    failed : tuple of str
        Which parts failed: ``"repeat"``, ``"reference"``, ``"external"``, ``"fallbacks"``, ``"fallback share"``,
        ``"diverged"``, ``"no figures"``.
    """

    reference: str
    rtol: float
    reference_diff: float
    repeat_diff: float
    worst: str | None
    external_diff: float | None
    fallback_steps: int
    reference_fallback_steps: int
    diverged: bool
    passed: bool
    messages: tuple[str, ...] = ()
    failed: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {"passed": self.passed, "reference": self.reference, "rtol": self.rtol,
                "reference_diff": _finite_or_none(self.reference_diff),
                "repeat_diff": _finite_or_none(self.repeat_diff),
                "worst_figure": self.worst, "external_diff": _finite_or_none(self.external_diff),
                "fallback_steps": self.fallback_steps, "reference_fallback_steps": self.reference_fallback_steps,
                "diverged": self.diverged, "failed": list(self.failed), "messages": list(self.messages)}


def _finite_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def load_reference(reference: str | Path | Mapping[str, Any] | None, model: str, road: str,
                    steps: int, scenario: str | None = None) -> dict[str, dict[str, float]]:
    """Figures per label from a recorded report (file or dict) or a plain ``{label: figures}`` mapping.

    A report must have been recorded on the same model, road and steps, and on the same scenario
    when it names one (reports written before ``scenario`` was recorded do not).
    """
    if reference is None:
        return {}
    if isinstance(reference, (str, Path)):
        p = Path(reference)
        try:
            doc = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigurationError(f"bench reference {str(p)!r}: cannot read it as JSON ({exc}). "
                                     "Give a file written by `flatmpc bench --json`.") from exc
    else:
        doc = dict(reference)
    if "rows" not in doc:
        return {str(k): {kk: float(vv) for kk, vv in v.items()} for k, v in doc.items()}
    if doc.get("schema") != SCHEMA:
        raise ConfigurationError(f"bench reference: expected schema {SCHEMA!r}, received {doc.get('schema')!r}.")
    got = (doc.get("model"), doc.get("road"), doc.get("steps"))
    if got != (model, road, steps):
        raise ConfigurationError(
            f"bench reference was recorded on model/road/steps {got}, this run is {(model, road, steps)}; "
            "a reference only makes sense on the same scenario. Rerun with the reference's --model/--road/--steps."
        )
    if "scenario" in doc and doc["scenario"] != scenario:
        raise ConfigurationError(
            f"bench reference was recorded on scenario {doc['scenario']!r}, this run is on {scenario!r}; "
            "rerun with the reference's --scenario."
        )
    return {r["label"]: {k: (math.nan if v is None else float(v)) for k, v in r["figures"].items()}
            for r in doc["rows"]}


def check_case(c: Any, cases: Mapping[str, Any], ref_info: tuple[CaseSpec, str], opts: BenchOptions,
           external: Mapping[str, Mapping[str, float]]) -> CorrectnessCheck:
    ref_spec, tol_name = ref_info
    ref = cases[ref_spec.label]
    rtol = opts.tolerance(tol_name)
    msgs: list[str] = []
    failed: list[str] = []
    if c.repeat_msgs:
        failed.append("repeat")
        n = len(c.repeat_msgs)
        msgs.append(c.repeat_msgs[0] if n == 1 else
                    f"{n} of {len(c.repeat_diffs)} timed runs differ from run 0 (first: {c.repeat_msgs[0]})")
    if ref is c:
        ref_diff, worst = 0.0, None
    else:
        cmp_ = compare_figures(c.figures, ref.figures, ref.units, rtol, opts.floor_fraction)
        ref_diff, worst = cmp_.max_diff, cmp_.worst
        if not cmp_.passed:
            failed.append("reference")
            msgs.append(f"differs from {ref_spec.label}: {cmp_.message}")
    ext = None
    if c.spec.label in external:
        e = compare_figures(c.figures, external[c.spec.label], c.units, opts.backend_rtol, opts.floor_fraction)
        ext = e.max_diff
        if not e.passed:
            failed.append("external")
            msgs.append(f"differs from the external reference: {e.message}")
    if c.fallbacks > ref.fallbacks:
        failed.append("fallbacks")
        msgs.append(f"{c.fallbacks} fallback steps, the reference has {ref.fallbacks}")
    n_steps = sum(getattr(c, "status_counts", {}).values())  # run 0's steps (none recorded: no share to check)
    if n_steps and c.fallbacks > FALLBACK_FAIL_SHARE * n_steps:
        failed.append("fallback share")
        msgs.append(f"fell back on {c.fallbacks} of {n_steps} steps ({100 * c.fallbacks / n_steps:.0f} %, more than "
                    f"{100 * FALLBACK_FAIL_SHARE:.0f} %): the closed loop is the fallback's, not the controller's")
    if c.diverged:
        failed.append("diverged")
        msgs.append("the closed loop diverged")
    if c.box_share is not None and c.box_share < opts.box_share:
        failed.append("not binding")
        msgs.append(f"box active on {100 * c.box_share:.0f} % of the steps, expected >= {100 * opts.box_share:.0f} %")
    if not c.figures:
        failed.append("no figures")
        msgs.append("no figures (the run stopped at step 0)")
    rep = max(c.repeat_diffs) if c.repeat_diffs else 0.0
    return CorrectnessCheck(ref_spec.label, rtol, ref_diff, rep, worst, ext, c.fallbacks, ref.fallbacks, c.diverged,
                            not msgs, tuple(msgs), tuple(failed))


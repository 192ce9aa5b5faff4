"""The result of :func:`~flatmpc.flatness.analysis.analyze`: :class:`FlatnessAnalysis`, its text and JSON."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.flatness.analysis.candidate import CandidateReport, DerivationCheck, ExtensionReport, point_text
from flatmpc.flatness.analysis.linear import LinearFlatOutput
from flatmpc.flatness.analysis.linearizability import AccessibilityReport, LinearizabilityReport

__all__ = ["FlatnessAnalysis"]


def _tuple(items: object) -> str:
    """``a`` for one item, ``(a, b)`` for several."""
    seq = list(items)  # type: ignore[call-overload]
    return seq[0] if len(seq) == 1 else f"({', '.join(seq)})"


def _pt(point: dict[str, float] | None) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in (point or {}).items())


@dataclass(frozen=True, eq=False)
class FlatnessAnalysis:
    """Is the system flat, and through which output.

    Attributes
    ----------
    system_name : str
        The analysed system.
    state_names, input_names, disturbance_names : tuple of str
        Its signals (the disturbances are constants of the vector-field analysis, sampled in the box).
    control_affine : bool
        f is affine in u; when False, the accessibility and linearizability tests are those of the
        affine extension (every input prolonged once).
    n_samples, seed : int
        The Sobol samples of the box and their seed.
    rtol : float
        Relative rank tolerance.
    box : dict of str to (float, float)
        The box analysed (states, inputs, disturbances).
    accessibility : AccessibilityReport
        Controllability: the strong accessibility rank.
    linearizability : LinearizabilityReport
        Static-feedback linearizability (involutivity of the G_k).
    linear : LinearFlatOutput
        The Brunovsky analysis of the system (linear) or of its linearization at the box's centre.
    linear_check : CandidateReport or None
        The linear flat output analysed on the system itself (None when there is none).
    candidate : CandidateReport
        The system's own (or the given) candidate output.
    candidate_output : casadi.SX
        That output's expression, shape (nu, 1).
    seconds : float
        Wall time of the analysis [s].
    """

    system_name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    control_affine: bool
    n_samples: int
    seed: int
    rtol: float
    box: dict[str, tuple[float, float]]
    accessibility: AccessibilityReport
    linearizability: LinearizabilityReport
    linear: LinearFlatOutput
    linear_check: CandidateReport | None
    candidate: CandidateReport
    candidate_output: ca.SX
    seconds: float

    # ------------------------------------------------------------------ verdicts
    @property
    def linearizable(self) -> bool:
        """Static feedback linearizable on the box."""
        return self.linearizability.linearizable

    @property
    def suggested_extension(self) -> dict[str, int] | None:
        """The candidate's dynamic extension when it makes the candidate a flat output, else None."""
        ext = self.candidate.extension
        return dict(ext.extension) if ext is not None and ext.flat else None

    @property
    def suggested_output(self) -> ca.SX | None:
        """A flat output as an SX expression usable as ``flat_output=``, shape (nu, 1), or None.

        The candidate when it is flat (possibly through :attr:`suggested_extension`), else the
        linearization's flat output when it is a flat output of the system itself.
        """
        if self.candidate.flat or self.suggested_extension is not None:
            return self.candidate_output
        if self.linear_check is not None and self.linear_check.flat:
            return self.linear.flat_output
        return None

    @property
    def suggested_text(self) -> tuple[str, ...]:
        """:attr:`suggested_output` as text (every digit, round-trips the coefficients); empty when None."""
        if self.candidate.flat or self.suggested_extension is not None:
            return self.candidate.output_text
        if self.linear_check is not None and self.linear_check.flat:
            return self.linear.exact_text
        return ()

    def verdict(self) -> str:
        """The answer in one or two sentences; a singular set the derivation found in the box is named."""
        c = self.candidate
        names = ", ".join(c.output_names)
        if c.flat:
            if c.singular_set_point is not None:
                return (f"flat away from its singular set: the output ({names}) is a flat output (static feedback) "
                        f"except where the decoupling matrix is singular, as at {point_text(c.singular_set_point)} "
                        "(derive_flatness's singular-set search, the point flatmpc derive names); keep the operating "
                        "range away from it (Signal.range, --box).")
            return f"flat: the output ({names}) is a flat output (static feedback)."
        ext = self.suggested_extension
        if ext is not None:
            d = c.extension.derivation if c.extension is not None else None
            away = (f" It is singular at {point_text(d.singular_point)} (derive_flatness's singular-set search on the "
                    "extended system): flat away from that set only." if d is not None and d.singular_point else "")
            return (f"flat through the dynamic extension {ext} with the output ({names}): "
                    f"derive_flatness(system, dynamic_extension={ext}).{away}")
        if self.linear_check is not None and self.linear_check.flat:
            given = _tuple(f"{n} = {t}" for n, t in zip(c.output_names, c.output_text, strict=True))
            lin, exact = _tuple(self.linear.text), _tuple(self.linear.exact_text)
            found = ("the Brunovsky flat output " + lin + " is a flat output" if self.linear.exact
                     else "the linearization's flat output " + lin + " is also a flat output of the nonlinear system")
            lc = self.linear_check
            away = (f" It is singular at {point_text(lc.singular_set_point)} (derive_flatness's singular-set search): "
                    "flat away from that set only." if lc.singular_set_point is not None else "")
            return (f"flat, but {given} is not a flat output; {found} (flat_output=analysis.suggested_output; "
                    f"with every digit: {exact}).{away}")
        if self.linearizable and self.linear.flat_output is None:
            return f"static feedback linearizable on the box, but {self.linear.message}."
        if self.linearizable:
            return ("static feedback linearizable on the box, but no flat output was found here: the linearization's "
                    "flat output is not one of the nonlinear system (a flat output y solves dy G_(n-1) = 0).")
        if len(self.input_names) == 1:  # one input: flat exactly where static feedback linearizable
            return ("not static feedback linearizable on the box, so not flat there: a system with one input is "
                    "flat exactly when it is static feedback linearizable (no output, no dynamic extension helps).")
        return "not static feedback linearizable on the box, and no flat output was found (candidate or extension)."

    # ------------------------------------------------------------------ text
    def summary(self) -> str:
        """A readable multi-line report."""
        n = len(self.state_names)
        lines = [f"flatness analysis of {self.system_name}: {n} states ({', '.join(self.state_names)}), "
                 f"{len(self.input_names)} input(s) ({', '.join(self.input_names)})"
                 + (f", disturbance(s) {', '.join(self.disturbance_names)} sampled as constants"
                    if self.disturbance_names else "")]
        lines.append(f"box: {self.n_samples} Sobol samples (seed {self.seed}), rank tolerance {self.rtol:g} x size; "
                     + ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in self.box.items()))
        if not self.control_affine:
            lines.append("f is not affine in u: the vector-field tests below are those of the affine extension "
                         "(every input prolonged once)")
        a = self.accessibility
        lines.append(f"controllability: strong accessibility rank {a.rank_min}"
                     + (f"..{a.rank_max}" if a.rank_max != a.rank_min else "")
                     + f" of {a.n} ({'accessible at every sample' if a.accessible else 'NOT accessible'}; "
                     f"spanned by {', '.join(a.fields)}; smallest s_min/s_max {a.margin_min:.3g} at "
                     f"{_pt(a.worst_point)})")
        lz = self.linearizability
        ranks = ", ".join(f"G_{d.k}: {d.rank_min}" + (f"..{d.rank_max}" if d.rank_max != d.rank_min else "")
                          for d in lz.distributions)
        if lz.linearizable:
            lines.append(f"static feedback linearizable: yes (ranks {ranks}; involutive at every sample, "
                         f"{lz.brackets_checked} brackets)")
        else:
            why = lz.failure.describe() if lz.failure is not None else ""
            lines.append(f"static feedback linearizable: NO, not static feedback linearizable (ranks {ranks}): {why}")
        lin = self.linear
        where = "the system is linear" if lin.exact else f"linearization at {_pt(lin.point)}"
        lines.append(f"Brunovsky form ({where}): Kalman rank {lin.kalman_rank} of {n}, controllability indices "
                     f"{lin.indices}")
        if lin.coefficients is None:
            lines.append(f"  no linear flat output: {lin.message}")
        else:
            norm = "largest coefficient 1" if lin.normalization == "max" else "first nonzero coefficient 1"
            lines.append(f"  flat output ({norm}):")
            for name, t in zip(self.candidate.output_names, lin.text, strict=True):
                lines.append(f"    {name} = {t}")
            lines.append("  exact: " + "; ".join(lin.exact_text))
            if self.linear_check is not None:
                lc = self.linear_check
                on = "on the system" if lin.exact else "on the nonlinear system"
                lines.append(f"  {on}: {lc.message}")
                if lc.derivation is not None:
                    lines.append(f"  {lc.derivation.describe()}")
        c = self.candidate
        lines.append("candidate output " + ", ".join(f"{nm} = {t}" for nm, t in zip(c.output_names, c.output_text,
                                                                                    strict=True)) + ":")
        lines.append(f"  {c.message}")
        if c.singular_point is not None:
            lines.append(f"  decoupling matrix closest to singular at {_pt(c.singular_point)} "
                         f"(s_min/s_max {c.decoupling_margin_min:.3g})")
        if c.derivation is not None:
            lines.append(f"  {c.derivation.describe()}")
        if c.extension is not None:
            for s in c.extension.steps:
                lines.append(f"  extension step: {s}")
            if c.extension.derivation is not None:
                lines.append(f"  extended system: {c.extension.derivation.describe()}")
        lines.append(f"verdict: {self.verdict()}")
        lines.append(f"({self.seconds:.2f} s)")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """Every field as JSON-compatible values (numbers, strings, lists, dicts, None)."""

        def check(d: DerivationCheck | None) -> dict[str, Any] | None:
            return None if d is None else {"derived": d.derived, "passed": d.passed,
                                           "relative_degrees": list(d.relative_degrees), "message": d.message,
                                           "singular_point": d.singular_point}

        def ext(e: ExtensionReport | None) -> dict[str, Any] | None:
            return None if e is None else {
                "extension": dict(e.extension), "found": e.found, "flat": e.flat,
                "relative_degrees": list(e.relative_degrees), "n_states": e.n_states, "steps": list(e.steps),
                "message": e.message, "derivation": check(e.derivation)}

        def cand(c: CandidateReport | None) -> dict[str, Any] | None:
            return None if c is None else {
                "outputs": dict(zip(c.output_names, c.output_text, strict=True)),
                "relative_degrees": list(c.relative_degrees), "n_states": c.n_states, "flat": c.flat,
                "decoupling_rank": [c.decoupling_rank_min, c.decoupling_rank_max],
                "decoupling_margin_min": c.decoupling_margin_min, "singular_fraction": c.singular_fraction,
                "singular_point": c.singular_point, "singular_set_point": c.singular_set_point,
                "zero_columns": list(c.zero_columns), "message": c.message,
                "derivation": check(c.derivation), "extension": ext(c.extension)}

        a, lz, lin = self.accessibility, self.linearizability, self.linear
        f = lz.failure
        return {
            "system": self.system_name,
            "states": list(self.state_names), "inputs": list(self.input_names),
            "disturbances": list(self.disturbance_names),
            "control_affine": self.control_affine,
            "n_samples": self.n_samples, "seed": self.seed, "rtol": self.rtol,
            "box": {k: list(v) for k, v in self.box.items()},
            "accessibility": {"rank": [a.rank_min, a.rank_max], "n": a.n, "accessible": a.accessible,
                              "fields": list(a.fields), "margin_min": a.margin_min, "worst_point": a.worst_point},
            "linearizable": lz.linearizable,
            "distributions": [{"k": d.k, "rank": [d.rank_min, d.rank_max], "margin_min": d.margin_min,
                               "worst_point": d.worst_point} for d in lz.distributions],
            "linearizability_failure": None if f is None else {
                "k": f.k, "kind": f.kind, "bracket": [f.a, f.b] if f.a else [], "point": f.point,
                "outside": f.outside, "fraction": f.fraction, "message": f.describe()},
            "brackets_checked": lz.brackets_checked,
            "linear": {"exact": lin.exact, "point": lin.point, "kalman_rank": lin.kalman_rank,
                       "controllability_indices": list(lin.indices),
                       "coefficients": None if lin.coefficients is None else np.asarray(lin.coefficients).tolist(),
                       "normalization": lin.normalization, "text": list(lin.text), "exact_text": list(lin.exact_text),
                       "message": lin.message, "check": cand(self.linear_check)},
            "candidate": cand(self.candidate),
            "suggested_output": list(self.suggested_text),
            "suggested_extension": self.suggested_extension,
            "verdict": self.verdict(),
            "seconds": self.seconds,
        }

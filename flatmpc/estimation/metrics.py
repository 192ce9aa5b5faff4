"""Estimation errors and consistency of a closed-loop run with an estimator.

Call contract
-------------
``estimation_metrics(result) -> EstimationMetrics`` compares the estimate the controller used at
each step (``result.estimate``) with the plant's truth: the states ``result.x[:N]`` and the
disturbance with its derivatives ``result.d[:N]`` (orders 0..2 are logged; a chain entry of a
higher order, and an offset of :func:`flatmpc.system.with_disturbances` whose truth is not logged,
is compared where the log has it). Per entry: RMS and peak error [its unit], the share of samples
within 3 sigma (``|e| <= 3 sqrt(P_ii)``), and over the run the mean NEES
``e' P^-1 e / n`` of the states (1 for a consistent filter) and the estimator's step time.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError

__all__ = ["EstimationMetrics", "estimation_errors", "estimation_metrics", "estimation_table"]


@dataclass(frozen=True)
class EstimationMetrics:
    """Estimation quality of one run (module docstring).

    Attributes
    ----------
    rms, peak : mapping of entry name to float
        RMS and largest |error| [the entry's unit].
    within_3sigma : mapping of entry name to float
        Share of samples with ``|e| <= 3 sigma`` (0..1).
    within_3sigma_all : float
        The same over every compared entry and sample.
    nees : float
        Mean over samples of ``e_x' P_xx^-1 e_x / nx`` (states only).
    step_median, step_p99, step_max : float
        The estimator's own time per step [s].
    """

    rms: Mapping[str, float]
    peak: Mapping[str, float]
    within_3sigma: Mapping[str, float]
    within_3sigma_all: float
    nees: float
    step_median: float
    step_p99: float
    step_max: float

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON)."""
        return {"rms": dict(self.rms), "peak": dict(self.peak), "within_3sigma": dict(self.within_3sigma),
                "within_3sigma_all": self.within_3sigma_all, "nees": self.nees,
                "step_time_s": {"median": self.step_median, "p99": self.step_p99, "max": self.step_max}}


def estimation_errors(result: Any) -> tuple[list[str], np.ndarray, np.ndarray]:
    """``(names, errors (N, m), std (N, m))`` of the entries whose truth is logged (module docstring).

    Raises
    ------
    ConfigurationError
        The result has no estimate.
    """
    est = result.estimate
    if est is None:
        raise ConfigurationError(
            "estimation_metrics: the result holds no estimate; run with an estimator (SimulationOptions(estimator="
            "'ekf')) to measure one."
        )
    n = est.s.shape[0]
    std = est.std
    names, errs, sds = [], [], []
    for j, name in enumerate(est.names):
        truth = None
        if name in result.state_names:
            truth = result.x[:n, result.state_names.index(name)]
        else:
            base, order = name, 0
            if "_d" in name and name.rsplit("_d", 1)[1].isdigit():
                base, order = name.rsplit("_d", 1)[0], int(name.rsplit("_d", 1)[1])
            if base in result.disturbance_names and order < result.d.shape[1]:
                truth = result.d[:n, order, result.disturbance_names.index(base)]
        if truth is None:
            continue
        names.append(name)
        errs.append(est.s[:, j] - truth)
        sds.append(std[:, j])
    return names, np.column_stack(errs) if errs else np.zeros((n, 0)), np.column_stack(sds) if sds else np.zeros((n, 0))


def estimation_metrics(result: Any) -> EstimationMetrics:
    """The estimation metrics of a run (module docstring)."""
    names, e, sd = estimation_errors(result)
    est = result.estimate
    inside = np.abs(e) <= 3.0 * sd
    nx = len(result.state_names)
    n = e.shape[0]
    if n:
        ex = est.s[:, :nx] - result.x[:n]
        Pxx = est.P[:, :nx, :nx]
        try:
            sol = np.linalg.solve(Pxx, ex[:, :, None])[:, :, 0]
            nees = float(np.mean(np.sum(ex * sol, axis=1)) / nx)
        except np.linalg.LinAlgError:
            nees = float("inf")
    else:
        nees = float("nan")
    st = np.asarray(est.step_time, dtype=float)
    return EstimationMetrics(
        rms={k: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, k in enumerate(names)},
        peak={k: float(np.max(np.abs(e[:, i]))) for i, k in enumerate(names)},
        within_3sigma={k: float(np.mean(inside[:, i])) for i, k in enumerate(names)},
        within_3sigma_all=float(np.mean(inside)) if inside.size else float("nan"),
        nees=nees,
        step_median=float(np.median(st)) if st.size else float("nan"),
        step_p99=float(np.percentile(st, 99)) if st.size else float("nan"),
        step_max=float(np.max(st)) if st.size else float("nan"),
    )


def estimation_table(rows: list[tuple[str, EstimationMetrics]]) -> str:
    """One aligned text table: RMS error and 3-sigma share per entry, NEES and step time, a column per run."""
    if not rows:
        return ""
    names = list(rows[0][1].rms)
    head = ["metric", *[lab for lab, _ in rows]]
    body = []
    for k in names:
        body.append([f"rms error {k}", *[f"{m.rms.get(k, float('nan')):.4g}" for _, m in rows]])
    for k in names:
        body.append([f"within 3 sigma {k}", *[f"{100 * m.within_3sigma.get(k, float('nan')):.1f} %" for _, m in rows]])
    body.append(["within 3 sigma (all)", *[f"{100 * m.within_3sigma_all:.2f} %" for _, m in rows]])
    body.append(["NEES / nx", *[f"{m.nees:.3g}" for _, m in rows]])
    body.append(["estimator step median", *[f"{1e6 * m.step_median:.1f} us" for _, m in rows]])
    body.append(["estimator step p99", *[f"{1e6 * m.step_p99:.1f} us" for _, m in rows]])
    widths = [max(len(r[j]) for r in [head, *body]) for j in range(len(head))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True)))

    return "\n".join([line(head), line(["-" * w for w in widths]), *[line(r) for r in body]])

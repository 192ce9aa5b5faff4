"""The measurements behind "Where we differ from the paper, and why", computed from the runs.

Call contract
-------------
::

    f = compute_findings(records, experiment)   # -> dict (JSON-friendly; every leaf a number, bool, str or None)

``records`` are the :class:`~flatmpc.reproduce.runs.RunRecord` of :data:`~flatmpc.reproduce.runs.DEFAULT_RUNS`
(missing or failed runs give ``None`` in the entries that need them); ``experiment`` is the
scenario's :class:`~flatmpc.experiment.Experiment` (system parameters, maps, road, v bounds).

=====================  ==========================================================================
key                    what is measured
=====================  ==========================================================================
acceleration_column    how far the paper's "chassis acceleration" is from our chassis and from our
                       wheel acceleration; the road's own acceleration zr''
v_bound                what |v| <= v_max means physically (v = L'''' = kt (zr'' - zu'')) and how
                       much of it MPC-DF uses; DF-FF's |v|; the largest force difference
input_hold             MPC-DF and DF-FF with u held over Ts (zero-order hold) vs the inner loop
paper_cost             how close MPC-DF is to DF-FF with the paper's cost; tire deflections
initial_state          the road's velocity at t = 0, L''' of a wheel at rest, what x0 = 0 does
backward_difference    DF-FF and MPC-DF with Euler-differenced road derivatives (paper eqs. 12, 15)
preview                MPC-DF with road preview: completed, or the time it diverged
timing                 MPC-DF per-step controller time [ms] vs the paper's average
=====================  ==========================================================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from flatmpc import paper
from flatmpc.errors import UnknownOptionError
from flatmpc.reproduce.runs import RunRecord, run_by_id
from flatmpc.reproduce.tables import CONTROLLERS, Statistic, paper_table

__all__ = ["V_BOUND_TOL", "compute_findings", "machine_info"]

V_BOUND_TOL = 1e-6
"""A step counts as "at the v bound" when ``|v| >= (1 - V_BOUND_TOL) * v_max``."""

_QUANTITIES = ("chassis_displacement", "suspension_deflection", "chassis_acceleration", "wheel_acceleration",
               "tire_deflection")


def machine_info() -> dict[str, Any]:
    """The machine the runs were timed on (:func:`flatmpc.bench.machine.machine_info` as a dict).

    CPU model from ``/proc/cpuinfo``, logical and usable CPUs, load average, package versions,
    the FastFunction path and the git commit of the source tree.
    """
    from flatmpc.bench.machine import machine_info as bench_machine_info

    return bench_machine_info().as_dict()


def _rec(records: Sequence[RunRecord], run_id: str) -> RunRecord | None:
    try:
        return run_by_id(records, run_id)
    except UnknownOptionError:
        return None


def _stat(records: Sequence[RunRecord], run_id: str, quantity: str, statistic: str) -> float | None:
    r = _rec(records, run_id)
    if r is None or r.metrics is None:
        return None
    return r.metrics.peak(quantity) if statistic == "peak" else r.metrics.rms(quantity)


def _ok(records: Sequence[RunRecord], run_id: str) -> bool | None:
    r = _rec(records, run_id)
    return None if r is None else r.ok


def _failed_at(records: Sequence[RunRecord], run_id: str) -> float | None:
    r = _rec(records, run_id)
    return None if r is None else r.failed_at_s


def _at_bound(v: np.ndarray, vmax: float) -> float:
    return float(np.mean(np.abs(v) >= (1.0 - V_BOUND_TOL) * vmax)) if v.size else math.nan


def _summary(records: Sequence[RunRecord], run_id: str) -> dict[str, Any]:
    """Completed flag, failure time and peak/RMS of the five table quantities of one run."""
    out: dict[str, Any] = {"completed": _ok(records, run_id), "failed_at_s": _failed_at(records, run_id)}
    for q in _QUANTITIES:
        for s in ("peak", "rms"):
            out[f"{q}_{s}"] = _stat(records, run_id, q, s)
    return out


def compute_findings(records: Sequence[RunRecord], experiment: Any) -> dict[str, Any]:
    """The measurements of the module docstring (see there for the keys)."""
    system = experiment.system
    p = dict(zip(system.parameter_names, (float(x) for x in system.p_default), strict=True))
    kt, mu = p["kt"], p["mu"]
    vmin, vmax_arr = experiment.scenario.v_bounds_array(system.nu)
    vmax = float(min(abs(vmin[0]), abs(vmax_arr[0])))
    out: dict[str, Any] = {}
    mpc, dff = _rec(records, "mpc-df"), _rec(records, "dfff")

    # --- the acceleration column
    acc: dict[str, Any] = {}
    if mpc is not None and dff is not None and mpc.metrics is not None and dff.metrics is not None:
        metrics = {"mpc-df": mpc.metrics, "dfff": dff.metrics}
        devs: dict[str, list[float]] = {"chassis_acceleration": [], "wheel_acceleration": []}
        stats: tuple[Statistic, ...] = ("peak", "rms")
        for stat in stats:
            for row in paper_table(stat, metrics).rows:
                if row.spec.ours_quantity in devs:
                    devs[row.spec.ours_quantity] += [abs(row.deviation_pct(k)) for k, _ in CONTROLLERS]
        acc["max_abs_deviation_wheel_pct"] = max(devs["wheel_acceleration"])
        acc["min_abs_deviation_chassis_pct"] = min(devs["chassis_acceleration"])
        if mpc.result is not None:
            zr2 = mpc.result.d[: mpc.result.n_steps, 2, 0]
            acc["road_acceleration_peak"] = float(np.max(np.abs(zr2)))
            acc["road_acceleration_rms"] = float(np.sqrt(np.mean(zr2**2)))
    out["acceleration_column"] = acc or None

    # --- the v bound
    vb: dict[str, Any] = {"kt": kt, "mu": mu, "v_max": vmax, "tire_acceleration_band": vmax / kt,
                          "force_band": mu / kt * vmax}
    if mpc is not None and mpc.result is not None and mpc.result.v is not None:
        v = mpc.result.v[:, 0]
        vb["mpc_df_v_max_abs"] = float(np.max(np.abs(v)))
        vb["mpc_df_v_at_bound_fraction"] = _at_bound(v, vmax)
        vb["mpc_df_force_peak"] = float(np.max(np.abs(mpc.result.u[:, 0])))
    if dff is not None and dff.result is not None and dff.result.v is not None:
        vb["dfff_v_max_abs"] = float(np.max(np.abs(dff.result.v[:, 0])))
    if (mpc is not None and dff is not None and mpc.ok and dff.ok and mpc.result is not None
            and dff.result is not None and mpc.result.n_steps == dff.result.n_steps):
        vb["max_force_difference"] = float(np.max(np.abs(mpc.result.u[:, 0] - dff.result.u[:, 0])))
    out["v_bound"] = vb

    # --- zero-order hold vs the inner loop
    out["input_hold"] = {"mpc-df_zoh": _summary(records, "mpc-df_zoh"), "dfff_zoh": _summary(records, "dfff_zoh"),
                         "mpc-df_zoh_u": _summary(records, "mpc-df_zoh_u")}

    # --- the paper's cost: MPC-DF vs DF-FF
    pc: dict[str, Any] = {}
    if mpc is not None and dff is not None and mpc.ok and dff.ok:
        ma, mb = mpc.metrics, dff.metrics
        rel = []
        if ma is not None and mb is not None:
            for q in _QUANTITIES[:-1]:  # the tire deflection of both is numerically zero, see below
                rel += [abs(100.0 * (ma.peak(q) / mb.peak(q) - 1.0)), abs(100.0 * (ma.rms(q) / mb.rms(q) - 1.0))]
        pc["max_abs_difference_pct"] = max(rel)
    for rid in ("mpc-df", "dfff", "dfff_zoh", "dfff_bd", "dfff_zoh_bd"):
        pc[f"tire_deflection_peak_{rid}"] = _stat(records, rid, "tire_deflection", "peak")
    pc["paper_tire_deflection_peak_dfff"] = float(paper.PEAK["dfff"]["tire_deflection"])
    pc["paper_tire_deflection_peak_mpc-df"] = float(paper.PEAK["mpc-df"]["tire_deflection"])
    dfff_tires = [pc[f"tire_deflection_peak_{r}"] for r in ("dfff", "dfff_zoh", "dfff_bd", "dfff_zoh_bd")]
    known = [t for t in dfff_tires if t is not None]
    pc["dfff_tire_deflection_peak_largest"] = max(known) if known else None
    pc["paper_over_largest_dfff_tire_deflection_peak"] = (
        pc["paper_tire_deflection_peak_dfff"] / max(known) if known and max(known) > 0 else None)
    hess = mpc.controller_gains.get("hessian", {}) if mpc is not None else {}
    pc["hessian_q_part_max"] = hess.get("H_minus_R_max")
    pc["hessian_diag_max"] = hess.get("H_diag_max")
    r = experiment.scenario.cost.R_matrix(system.nu)
    pc["R"] = float(r[0, 0])
    pc["tire_deflection_final_mpc-df"] = (
        float(abs(mpc.result.quantity("tire_deflection")[-1])) if mpc is not None and mpc.ok and mpc.result is not None
        else None)
    out["paper_cost"] = pc

    # --- the initial state
    maps, road = experiment.maps, experiment.disturbance
    orders = maps.n_dbar_orders
    d0 = np.asarray(road.evaluate(np.array([0.0]), max(orders - 1, 0)))[0, :orders, :].reshape(-1)
    z_rest = np.asarray(maps.to_flat(np.zeros(system.nx), d0, system.p_default), dtype=float).reshape(-1)
    ist: dict[str, Any] = {"road_velocity_0": float(d0[1]) if d0.size > 1 else 0.0,
                           "top_flat_coordinate_at_rest": float(z_rest[-1]),
                           "seconds_to_remove_at_v_max": abs(float(z_rest[-1])) / vmax}
    ist["mpc-df_x0"] = _summary(records, "mpc-df_x0")
    ist["dfff_x0"] = _summary(records, "dfff_x0")
    r0 = _rec(records, "mpc-df_x0")
    ist["mpc-df_x0_v_at_bound_fraction"] = (
        _at_bound(r0.result.v[:, 0], vmax) if r0 is not None and r0.result is not None and r0.result.v is not None
        and r0.result.n_steps else None)
    out["initial_state"] = ist

    # --- Euler-differenced road derivatives
    bd: dict[str, Any] = {
        "dfff_bd": _summary(records, "dfff_bd"), "dfff_zoh_bd": _summary(records, "dfff_zoh_bd"),
        "mpc-df_bd": _summary(records, "mpc-df_bd"),
        "paper_tire_deflection_rms_dfff": float(paper.RMS["dfff"]["tire_deflection"]),
    }
    t_bd = bd["dfff_bd"]["tire_deflection_peak"]
    bd["paper_over_dfff_bd_tire_peak"] = float(paper.PEAK["dfff"]["tire_deflection"]) / t_bd if t_bd else None
    out["backward_difference"] = bd

    # --- preview (its cost: the scenario's, with the per-controller overrides of the model file)
    pr = _rec(records, "mpc-df-preview")
    pv_opts = experiment.scenario.controller_options.get("mpc-df-preview", {})
    preview_cost = {"Q": dict(pv_opts.get("Q", experiment.scenario.cost.Q)),
                    "quantities": dict(pv_opts.get("quantities", experiment.scenario.cost.quantities))}
    out["preview"] = {"mpc-df-preview": _summary(records, "mpc-df-preview"),
                      "mpc-df-preview_zoh": _summary(records, "mpc-df-preview_zoh"),
                      "mpc-df-preview_wide": _summary(records, "mpc-df-preview_wide"),
                      "v_at_bound_fraction": (
                          _at_bound(pr.result.v[:, 0], vmax) if pr is not None and pr.result is not None
                          and pr.result.v is not None and pr.result.n_steps else None),
                      "state_weights": {k: float(w) for k, w in preview_cost["Q"].items()},
                      "quantity_weights": {k: float(w) for k, w in preview_cost["quantities"].items()},
                      "dfff": _summary(records, "dfff")}

    # --- timing
    tm: dict[str, Any] = {"paper_average_ms": 1e3 * float(paper.PAPER_AVG_OPT_TIME_S)}
    if mpc is not None and mpc.result is not None and mpc.result.n_steps:
        st = 1e3 * np.asarray(mpc.result.step_time, dtype=float)
        tm.update(median_ms=float(np.median(st)), p99_ms=float(np.percentile(st, 99)), max_ms=float(np.max(st)),
                  mean_ms=float(np.mean(st)), steps=int(st.size))
        tm["paper_average_over_our_mean"] = tm["paper_average_ms"] / tm["mean_ms"]
    out["timing"] = tm
    return out

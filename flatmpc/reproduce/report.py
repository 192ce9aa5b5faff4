"""``report.md`` of ``flatmpc reproduce``: settings, tables, claims, figures, timing, differences.

Call contract
-------------
::

    text = render_report(results, figures=paths, out_dir=out)   # -> str (markdown)

``results`` is the dict written to ``results.json`` (:meth:`ReproductionResult.as_dict
<flatmpc.reproduce.ReproductionResult.as_dict>`). Every number in the report is formatted from that
dict with :func:`~flatmpc.reproduce.tables.fmt` (4 significant digits) or
:func:`~flatmpc.reproduce.tables.fmt_pct`, so the report and ``results.json`` cannot disagree;
the statements of "Where we differ" pick their wording from comparisons of those numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from flatmpc import paper
from flatmpc.reproduce.figures import FIGURES
from flatmpc.reproduce.tables import CLAIM_FACTOR, fmt, fmt_pct

__all__ = ["render_report"]

_QUANTITIES = (
    ("chassis_displacement", "zs [m]"),
    ("suspension_deflection", "zs - zu [m]"),
    ("chassis_acceleration", "zs'' [m/s^2]"),
    ("wheel_acceleration", "zu'' [m/s^2]"),
    ("tire_deflection", "zu - zr [m]"),
)


def _n(x: float | None, unit: str = "") -> str:
    """A number with its unit, or "n/a" for a run that did not complete."""
    if x is None:
        return "n/a (run did not complete)"
    return fmt(x) + (f" {unit}" if unit else "")


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]], right_from: int = 1) -> str:
    align = ["---" if j < right_from else "---:" for j in range(len(head))]
    out = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _table_md(table: Mapping[str, Any]) -> str:
    head = ["quantity", "unit", "MPC-DF ours", "MPC-DF paper", "deviation", "DF-FF ours", "DF-FF paper", "deviation"]
    rows = []
    for r in table["rows"]:
        row = [r["label"], r["unit"]]
        for key in ("mpc-df", "dfff"):
            row += [fmt(r[key]["ours"]), fmt(r[key]["paper"]), fmt_pct(r[key]["deviation_pct"])]
        rows.append(row)
    return _md_table(head, rows, right_from=2)


def _claims_md(claims: Sequence[Mapping[str, Any]]) -> str:
    head = ["claim (MPC-DF vs DF-FF)", "ours compared", "stat", "claimed", "paper's own tables", "ours", "criterion",
            "verdict"]
    rows = [[c["text"], c["ours_quantity"], c["statistic"], fmt_pct(c["claimed_pct"]), fmt_pct(c["paper_tables_pct"]),
             fmt_pct(c["ours_pct"]), c["criterion"], "**reproduced**" if c["reproduced"] else "**not reproduced**"]
            for c in claims]
    return _md_table(head, rows, right_from=3)


def _runs_md(runs: Mapping[str, Mapping[str, Any]]) -> str:
    head = ["run", "role", "controller", "input hold", "road derivatives", "initial state", "steps", "wall [s]",
            "outcome"]
    rows = []
    for rid, r in runs.items():
        if r["completed"]:
            outcome = "completed"
        elif r["failed_at_s"] is not None:
            outcome = f"failed at t = {fmt(r['failed_at_s'])} s"
        else:
            outcome = "failed"
        rows.append([f"`{rid}`", r["role"], r["controller"], r["input_hold"], r["disturbance_derivatives"],
                     r["initial_state"], str(r["n_steps"]), f"{r['wall_s']:.2f}", outcome])
    return _md_table(head, rows, right_from=6)


def _all_runs_md(runs: Mapping[str, Mapping[str, Any]], stat: str) -> str:
    head = ["run", *[lbl for _, lbl in _QUANTITIES]]
    rows = []
    for rid, r in runs.items():
        m = r["metrics"]
        if m is None:
            rows.append([f"`{rid}`", *["did not complete"] * len(_QUANTITIES)])
            continue
        rows.append([f"`{rid}`", *[fmt(m["quantities"][q][stat]) for q, _ in _QUANTITIES]])
    return _md_table(head, rows)


def _settings_md(s: Mapping[str, Any]) -> list[str]:
    out = ["## Settings", ""]
    p = s["paper"]
    rows = [
        ["sample time Ts [s]", fmt(p["Ts"]), fmt(s["Ts"])],
        ["horizon Np [steps]", str(p["Np"]), str(s["Np"])],
        ["v bounds [kg m/s^4]", f"{fmt(p['v_min'])} .. {fmt(p['v_max'])}",
         f"{fmt(s['v_bounds'][0])} .. {fmt(s['v_bounds'][1])}"],
        ["duration [s]", fmt(p["duration"]), fmt(s["duration"])],
    ]
    out += ["Given by the paper (Section 5) and used here:", "",
            _md_table(["setting", "paper", "ours"], rows), ""]
    if not all(s["same_as_paper"].values()):
        diff = [k for k, v in s["same_as_paper"].items() if not v]
        out += [f"**This run differs from the paper's settings in: {', '.join(diff)}** "
                "(a reduced `--duration`; the tables below are then not comparable with the paper's).", ""]
    q_rows = [[f"`{k}`", fmt(w), fmt(w ** -0.5) if w > 0 else "-", s["state_units"].get(k, "")]
              for k, w in s["Q"].items()]
    out += [
        "Not given by the paper, chosen in `models/quarter_car.py` (`scenario()`):", "",
        _md_table(["Q entry", "weight", "1/sqrt(weight)", "unit"], q_rows), "",
        f"* R (on v = L'''') = {fmt(s['R'])} = 1/({fmt(s['R'] ** -0.5)})^2; terminal weight: "
        f"{s['terminal'] if s['terminal'] else 'none'}; weights on performance quantities: "
        + (", ".join(f"{k} {fmt(w)}" for k, w in s["quantity_weights"].items()) or "none") + ".",
        f"* DF-FF: repeated real pole at -{fmt(s['dfff_bandwidth'])} rad/s on the 4-integrator chain of L, "
        f"gains K = [{', '.join(fmt(k) for k in s['dfff_K'])}] (coefficients of (s + w)^4 below the leading 1); "
        f"closed-loop poles as computed: {', '.join(_pole(pl) for pl in s['dfff_poles'])} rad/s.",
        f"* Road `{s['road']}` (paper eqs. 16-17); initial state `{s['initial_state']}`: x0 = "
        + ", ".join(f"{k} = {fmt(v)}" for k, v in s["x0"].items()) + ".",
        f"* Plant: the nonlinear model (paper eqs. 1-4, Table 1), {s['integrator']} with {s['substeps']} substeps "
        f"per Ts; flat controllers with input hold `{s['input_hold']}` (v held, eq. 15 evaluated at every "
        "integration stage); the passive suspension with a zero-order hold of u = 0.",
        f"* MPC-DF QP solver `{s['mpc_df_options'].get('solver', '?')}`; the controller's own summary:", "",
        "```text", s["mpc_df_describe"], "```", "",
        "How they were chosen (the scenario's docstring, `models/quarter_car.py`):", "",
        *["> " + line if line else ">" for line in s["scenario_rationale"].splitlines()], "",
    ]
    return out


def _pole(pl: Any) -> str:
    if isinstance(pl, (list, tuple)) and len(pl) == 2:
        re, im = float(pl[0]), float(pl[1])
        return fmt(re) if im == 0 else f"{fmt(re)}{'+' if im >= 0 else '-'}{fmt(abs(im))}j"
    return fmt(float(pl))


def _summary_peak(summary: Mapping[str, Any], q: str) -> float | None:
    return summary.get(f"{q}_peak")


def _differ_md(res: Mapping[str, Any]) -> list[str]:
    f = res["findings"]
    tables = res["tables"]
    out = ["## Where we differ from the paper, and why", "",
           "Every number below is computed in this run (see `results.json`, key `findings`).", ""]

    # 1. acceleration column
    acc = f["acceleration_column"]
    peak_rows = {r["ours_quantity"]: r for r in tables["peak"]["rows"] if r["paper_quantity"] == "chassis_acceleration"}
    wheel_close = acc["max_abs_deviation_wheel_pct"] < acc["min_abs_deviation_chassis_pct"]
    out += [
        "**1. The paper's \"chassis acceleration\" column behaves like our wheel (unsprung) acceleration.** "
        f"Against our wheel acceleration zu'' the paper's four acceleration figures deviate by at most "
        f"{fmt(acc['max_abs_deviation_wheel_pct'])} %; against our chassis acceleration zs'' by at least "
        f"{fmt(acc['min_abs_deviation_chassis_pct'])} % (peak: ours "
        f"{fmt(peak_rows['chassis_acceleration']['mpc-df']['ours'])} m/s^2 vs the paper's "
        f"{fmt(peak_rows['chassis_acceleration']['mpc-df']['paper'])} m/s^2 for MPC-DF). "
        + ("So the column matches the wheel, not the chassis. " if wheel_close else
           "In this run the column is NOT closer to the wheel than to the chassis. ")
        + "Physically: with L held near 0 the wheel follows the road (zu ~ zr), so zu'' ~ zr'', and the road's "
        f"own acceleration has peak {_n(acc['road_acceleration_peak'], 'm/s^2')} and RMS "
        f"{_n(acc['road_acceleration_rms'], 'm/s^2')}. Both acceleration rows are in Tables 2-3, labelled.", "",
    ]

    # 2. v bound
    vb = f["v_bound"]
    out += [
        "**2. What -3000 <= v <= 3000 allows physically.** v = L'''' = kt (zr'' - zu''), so |v| <= "
        f"{fmt(vb['v_max'])} means |zr'' - zu''| <= v_max/kt = {fmt(vb['tire_acceleration_band'])} m/s^2 "
        f"(kt = {fmt(vb['kt'])} N/m), and through eq. 15, u = (mu/kt) v + (the force that makes v = 0), it moves the "
        f"actuator force by at most (mu/kt) v_max = {fmt(vb['force_band'])} N around the flat-linearizing force "
        f"(mu = {fmt(vb['mu'])} kg), whose peak here is {_n(vb.get('mpc_df_force_peak'), 'N')}. MPC-DF's largest "
        f"|v| is {_n(vb.get('mpc_df_v_max_abs'))} and it sits at the bound in "
        f"{_n(vb.get('mpc_df_v_at_bound_fraction'))} of the steps (fraction); DF-FF (no bound) reaches |v| = "
        f"{_n(vb.get('dfff_v_max_abs'))}. The largest "
        f"difference between the two controllers' forces over the run is {_n(vb.get('max_force_difference'), 'N')}.",
        "",
    ]

    # 3. hold
    ih = f["input_hold"]
    mz, dz = ih["mpc-df_zoh"], ih["dfff_zoh"]
    mpc_peak = {r["ours_quantity"]: r["mpc-df"]["ours"] for r in tables["peak"]["rows"]}
    dff_peak = {r["ours_quantity"]: r["dfff"]["ours"] for r in tables["peak"]["rows"]}
    pub_mpc = {r["ours_quantity"]: r["mpc-df"]["paper"] for r in tables["peak"]["rows"]}
    if mz["chassis_displacement_peak"] is None:
        zoh_text = "MPC-DF with a zero-order hold did not complete"
    else:
        ratio = mz["chassis_displacement_peak"] / mpc_peak["chassis_displacement"]
        zoh_text = (
            f"MPC-DF's chassis displacement peak is {fmt(mz['chassis_displacement_peak'])} m (RMS "
            f"{fmt(mz['chassis_displacement_rms'])} m), {fmt(ratio)} times its "
            f"{fmt(mpc_peak['chassis_displacement'])} m "
            f"with the inner loop and against the paper's {fmt(pub_mpc['chassis_displacement'])} m; its chassis "
            f"acceleration peak is {fmt(mz['chassis_acceleration_peak'])} m/s^2 (inner loop "
            f"{fmt(mpc_peak['chassis_acceleration'])} m/s^2) and its suspension deflection peak "
            f"{fmt(mz['suspension_deflection_peak'])} m (inner loop {fmt(mpc_peak['suspension_deflection'])} m, paper "
            f"{fmt(pub_mpc['suspension_deflection'])} m)")
    mu_ = ih.get("mpc-df_zoh_u", {})
    if not mu_ or mu_.get("completed") is None:
        u_text = "not run"
    elif not mu_["completed"]:
        u_text = f"does not complete (t = {_n(mu_['failed_at_s'], 's')})"
    else:
        u_text = (f"chassis displacement peak {_n(mu_['chassis_displacement_peak'], 'm')}, chassis acceleration "
                  f"peak {_n(mu_['chassis_acceleration_peak'], 'm/s^2')}, suspension deflection peak "
                  f"{_n(mu_['suspension_deflection_peak'], 'm')}")
        a, b = mu_["chassis_displacement_peak"], mz.get("chassis_displacement_peak")
        if b and abs(a - b) <= 0.01 * abs(b):
            u_text += (": within 1 % of the v-held prediction's, so the prediction's hold is not what degrades "
                       "MPC-DF here (nor a road missing from the prediction: the preview variant, 7. below, fares "
                       "alike under the zero-order hold); what differs is where eq. 15 acts: continuously in the "
                       "inner loop, where its road terms (kt zr, kt zr'') cancel the road's force at every "
                       "instant, and only at the samples under the zero-order hold")
    out += [
        "**3. Zero-order hold vs the inner linearizing loop.** With u held over the 5 ms step instead of eq. 15 "
        f"evaluated continuously: {zoh_text}. The inner loop (v held, eq. 15 "
        "evaluated at every integration stage, as a continuous Simulink block computes it) is what brings MPC-DF "
        "to DF-FF's numbers. DF-FF (unbounded v) is good under both holds: chassis displacement peak "
        f"{_n(dz['chassis_displacement_peak'], 'm')} with the zero-order hold vs "
        f"{fmt(dff_peak['chassis_displacement'])} m "
        "with the inner loop. The scenario uses the inner loop. Not in the paper: MPC-DF whose prediction holds u "
        f"as the plant does (`prediction_hold='u'`, docs/limits.md) under the zero-order hold: {u_text}.", "",
    ]

    # 4. paper cost
    pc = f["paper_cost"]
    claims = res["claims"]
    reductions = [c for c in claims if c["claimed_pct"] < 0]
    n_red = sum(1 for c in reductions if c["reproduced"])
    diff = pc.get("max_abs_difference_pct")
    same = diff is not None and diff < 1.0
    tire_tiny = max(pc["tire_deflection_peak_mpc-df"] or 0.0, pc["tire_deflection_peak_dfff"] or 0.0) < (
        0.01 * pc["paper_tire_deflection_peak_mpc-df"])
    out += [
        "**4. With the paper's cost, MPC-DF's optimum is DF-FF's manifold"
        + (", so the claimed improvements are not reproduced.** " if n_red == 0 else ".** ")
        + "The paper drops Dr from the prediction and puts Q on sigma Z = x - Dr dbar; that cost is zero on L = 0 "
        "(z = 0, v = 0), which DF-FF enforces exactly and the flat origin starts on. Over chassis displacement, "
        f"suspension deflection and both accelerations (peak and RMS) our MPC-DF and DF-FF differ by at most "
        f"{_n(diff)} %"
        + (" - the two are the same controller in effect" if same else "")
        + f", where the paper claims 60 % and 7 % improvements; {n_red} of {len(reductions)} checks of the claimed "
        "reductions pass"
        + (" (and the acceleration bound passes only because the two are equal). " if same else ". ")
        + "Tire deflection: "
        + (f"both of ours are numerically zero (peak {_n(pc['tire_deflection_peak_mpc-df'], 'm')} for MPC-DF, "
           f"{_n(pc['tire_deflection_peak_dfff'], 'm')} for DF-FF, under 1 % of the paper's MPC-DF), "
           if tire_tiny else
           f"ours peak at {_n(pc['tire_deflection_peak_mpc-df'], 'm')} (MPC-DF) and "
           f"{_n(pc['tire_deflection_peak_dfff'], 'm')} (DF-FF), ")
        + f"while the paper's DF-FF has {fmt(pc['paper_tire_deflection_peak_dfff'])} m and its MPC-DF "
        f"{fmt(pc['paper_tire_deflection_peak_mpc-df'])} m; so the percentage change of our tire deflection (claims "
        "table) compares two round-off-level numbers and means nothing. MPC-DF's tire deflection is "
        f"{_n(pc['tire_deflection_final_mpc-df'], 'm')} at the last sample (Figure 7): with these weights the Q "
        f"part of the QP's Hessian, max |H - Rbar| = {_n(pc['hessian_q_part_max'])}, is negligible beside "
        f"R = {fmt(pc['R'])} (max diag H = {_n(pc['hessian_diag_max'])}), so MPC-DF's feedback on the flat chain is "
        "weak. Our DF-FF's tire deflection "
        + ("stays below the paper's" if (pc["paper_over_largest_dfff_tire_deflection_peak"] or 0.0) > 1.0
           else "does not stay below the paper's")
        + " under every hold and "
        f"derivative source we ran: zero-order hold {_n(pc['tire_deflection_peak_dfff_zoh'], 'm')}, Euler "
        f"differences {_n(pc['tire_deflection_peak_dfff_bd'], 'm')}, both "
        f"{_n(pc['tire_deflection_peak_dfff_zoh_bd'], 'm')}; the paper's is "
        f"{_n(pc['paper_over_largest_dfff_tire_deflection_peak'])} times the largest of these. We did not tune Q or R "
        "toward the paper's numbers: no weight moves the minimum of this cost off L = 0.", "",
    ]

    # 5. Euler differences
    bd = f["backward_difference"]
    k = bd["paper_over_dfff_bd_tire_peak"]
    if k is None:
        verdict = "the Euler-differenced DF-FF run did not complete"
    elif 1.0 <= k < 10.0:
        verdict = (f"the differencing gives DF-FF a tire deflection of the paper's order of magnitude, the paper's "
                   f"still {fmt(k)} times larger")
    elif k < 1.0:
        verdict = f"the differencing gives DF-FF a tire deflection larger than the paper's ({fmt(k)} times)"
    else:
        verdict = f"the paper's is still {fmt(k)} times larger, so differencing does not explain it"
    out += [
        "**5. Euler-differenced road derivatives (paper eqs. 12, 15).** Feeding the controllers zrd = "
        "(zr(k) - zr(k-1))/Ts and the second difference instead of the exact derivatives raises DF-FF's tire "
        f"deflection peak from {fmt(dff_peak['tire_deflection'])} m (numerically zero) to "
        f"{_n(bd['dfff_bd']['tire_deflection_peak'], 'm')} (RMS {_n(bd['dfff_bd']['tire_deflection_rms'], 'm')}) with "
        f"the inner loop and {_n(bd['dfff_zoh_bd']['tire_deflection_peak'], 'm')} (RMS "
        f"{_n(bd['dfff_zoh_bd']['tire_deflection_rms'], 'm')}) with the zero-order hold, vs the paper's "
        f"{fmt(pc['paper_tire_deflection_peak_dfff'])} m (RMS {fmt(bd['paper_tire_deflection_rms_dfff'])} m): "
        f"{verdict}. "
        "MPC-DF with Euler differences: chassis displacement peak "
        f"{_n(bd['mpc-df_bd']['chassis_displacement_peak'], 'm')}"
        f" (analytic {fmt(mpc_peak['chassis_displacement'])} m), tire deflection peak "
        f"{_n(bd['mpc-df_bd']['tire_deflection_peak'], 'm')}.", "",
    ]

    # 6. initial state
    ist = f["initial_state"]
    m0, d0 = ist["mpc-df_x0"], ist["dfff_x0"]
    if m0["completed"]:
        m0_text = (f"completes, with chassis displacement peak {_n(m0['chassis_displacement_peak'], 'm')} and wheel "
                   f"acceleration peak {_n(m0['wheel_acceleration_peak'], 'm/s^2')}")
    elif m0["completed"] is None:
        m0_text = "was not run"
    else:
        m0_text = (f"diverges: a state leaves the simulator's limit at t = {_n(m0['failed_at_s'], 's')}, with v at "
                   f"its bound in {_n(ist['mpc-df_x0_v_at_bound_fraction'])} of the steps until then (fraction)")
    out += [
        "**6. Initial state.** The paper does not state one. Its road moves at zr'(0) = "
        f"{fmt(ist['road_velocity_0'])} m/s at t = 0, so a wheel at rest (x0 = 0) starts with L''' = kt (zr' - zu') "
        f"= {fmt(ist['top_flat_coordinate_at_rest'])} kg m/s^3, which |v| <= v_max needs at least "
        f"{fmt(ist['seconds_to_remove_at_v_max'])} s to remove. From x0 = 0, MPC-DF {m0_text}; DF-FF "
        + ("completes, with a start-up transient: wheel acceleration peak "
           f"{_n(d0['wheel_acceleration_peak'], 'm/s^2')} and chassis acceleration peak "
           f"{_n(d0['chassis_acceleration_peak'], 'm/s^2')} (vs {fmt(dff_peak['wheel_acceleration'])} and "
           f"{fmt(dff_peak['chassis_acceleration'])} m/s^2 from the flat origin)" if d0["completed"] else
           "was not run" if d0["completed"] is None else f"does not complete (t = {_n(d0['failed_at_s'], 's')})")
        + ". The scenario therefore starts on the flat origin of the road (the wheel already rolling with it).", "",
    ]

    # 7. preview
    pr = f["preview"]
    p_in, p_z, p_w = pr["mpc-df-preview"], pr["mpc-df-preview_zoh"], pr["mpc-df-preview_wide"]

    def outcome(sm: Mapping[str, Any], what: str) -> str:
        if sm["completed"] is None:
            return f"{what}: not run"
        if sm["completed"]:
            return (f"{what}: completes, chassis displacement peak {_n(sm['chassis_displacement_peak'], 'm')}, tire "
                    f"deflection peak {_n(sm['tire_deflection_peak'], 'm')}")
        return f"{what}: **diverges** at t = {_n(sm['failed_at_s'], 's')}"

    out += [
        "**7. MPC-DF with preview** (the previewed road in the prediction, Dr kept, so the cost weighs the "
        "physical quantities rather than x - Dr dbar; cost: "
        + _weights_text(pr["state_weights"], pr["quantity_weights"])
        + "). "
        + "; ".join([
            outcome(p_in, "In the default settings (inner loop)")
            + ("" if pr["v_at_bound_fraction"] is None else
               f", v at its bound in {fmt(pr['v_at_bound_fraction'])} of the steps (fraction)"),
            outcome(p_w, "with the v bound widened to 1e7"),
            outcome(p_z, "with u held over Ts"),
        ])
        + ". "
        + ("A failure that persists with the wide bound is not caused by the v bound. " if (
            p_in["completed"] is False and p_w["completed"] is False) else "")
        + (f"Against DF-FF (inner loop): chassis displacement peak {_n(p_in['chassis_displacement_peak'], 'm')} vs "
           f"{_n(pr['dfff']['chassis_displacement_peak'], 'm')}, suspension deflection RMS "
           f"{_n(p_in['suspension_deflection_rms'], 'm')} vs {_n(pr['dfff']['suspension_deflection_rms'], 'm')}, "
           f"tire deflection peak {_n(p_in['tire_deflection_peak'], 'm')} vs "
           f"{_n(pr['dfff']['tire_deflection_peak'], 'm')}: preview trades chassis displacement for suspension "
           "travel, a different point on the comfort / road-holding trade-off (notebooks/03_tuning.ipynb sweeps it). "
           if p_in["completed"] and pr["dfff"]["completed"] else "")
        + "The variant is reported, not used for the tables; the command's exit code does not depend on it.", "",
    ]

    return out


def _weights_text(state_weights: Mapping[str, float], quantity_weights: Mapping[str, float]) -> str:
    """``"Q on zs 4e+04; W on chassis_acceleration 1, ..."`` for the report."""
    parts = []
    if state_weights:
        parts.append("Q on " + ", ".join(f"{k} {w:.3g}" for k, w in state_weights.items() if w))
    if quantity_weights:
        parts.append("W on " + ", ".join(f"{k} {w:.3g}" for k, w in quantity_weights.items() if w))
    return "; ".join(parts) or "no state or quantity weights"


def render_report(res: Mapping[str, Any], *, figures: Sequence[Path], out_dir: Path) -> str:
    """The markdown report (see the module docstring); ``figures`` are the six PNGs in ``out_dir``."""
    s = res["settings"]
    tm = res["findings"]["timing"]
    mach = res["machine"]
    load = "/".join(f"{x:.2f}" for x in mach["load_average"])
    lines = [
        "# Reproduction: differential-flatness MPC of a nonlinear quarter car",
        "",
        f"Source: {paper.CITATION}, Section 5 (Figures 3-8, Tables 2-3).",
        "",
        f"Generated by `flatmpc reproduce` (flatmpc {res['flatmpc_version']}): {len(res['runs'])} simulations of "
        f"{fmt(s['duration'])} s each, in {res['wall_s']:.1f} s wall time (interpreter start-up excluded) on "
        f"{mach['cpu_model']} "
        f"({mach['usable_cpus']} of {mach['logical_cpus']} logical CPUs usable, load average {load} when the runs "
        f"ended), source commit {mach['git_commit'] or 'unknown'}"
        + (f" with uncommitted changes in {len(mach['git_dirty'])} files of flatmpc/" if mach["git_dirty"] else "")
        + ". Package versions and the compiled path are in `results.json` (key `machine`).",
        "",
    ]
    lines += _settings_md(s)
    lines += ["## Runs", "", _runs_md(res["runs"]), ""]
    failed = [rid for rid, r in res["runs"].items() if not r["completed"]]
    for rid in failed:
        lines += [f"* `{rid}` ({res['runs'][rid]['role']}) did not complete: {res['runs'][rid]['error']}"]
    if failed:
        lines += [""]
    lines += [
        "## Table 2: peak values", "",
        "Deviation = 100 (ours / paper - 1). The paper's \"chassis acceleration\" column is compared with our "
        "chassis acceleration and with our wheel acceleration (see \"Where we differ\", item 1).", "",
        _table_md(res["tables"]["peak"]), "",
        "## Table 3: RMS values", "",
        _table_md(res["tables"]["rms"]), "",
        "## Headline claims", "",
        "Our change = 100 (MPC-DF / DF-FF - 1), for the peak and the RMS (the paper states each claim for both). "
        f"A claimed reduction c counts as reproduced when ours has the same sign and lies within a factor "
        f"{fmt(CLAIM_FACTOR)} of it (between {fmt(CLAIM_FACTOR)} c and c / {fmt(CLAIM_FACTOR)}): the paper says "
        "\"around\" and gives neither Q, R nor the DF-FF poles, so the size of the improvement depends on weights "
        "we cannot match, yet a factor of 2 still separates an effect of the claimed order from no effect or the "
        "opposite one. The acceleration claim is a bound (\"less than 1 % worse\"): reproduced when ours is at "
        "most +1 %. The column \"paper's own tables\" is the change computed from the paper's Tables 2-3.", "",
        _claims_md(res["claims"]), "",
        "## Figures", "",
        "Same layout and legend as the paper's (MATLAB colours in the caption's order; DF-FF dashed on top of "
        "MPC-DF, as the two coincide). Figure 5 has a second panel with the wheel acceleration.", "",
    ]
    for (_, caption), path in zip(FIGURES, figures, strict=True):
        rel = path.relative_to(out_dir) if path.is_relative_to(out_dir) else path
        lines += [f"![{caption}]({rel.as_posix()})", "", f"*{caption}*", ""]
    lines += [
        "## All runs", "",
        "Peak values of every run (diagnostics included):", "",
        _all_runs_md(res["runs"], "peak"), "",
        "RMS values:", "",
        _all_runs_md(res["runs"], "rms"), "",
        "## MPC-DF solve time per step", "",
        f"Controller time per step (flat coordinates, QP, input map), measured by the simulator around "
        f"`controller.step` over {tm.get('steps', 0)} steps on {mach['cpu_model']} (a machine shared with other "
        f"work: load average {load} against {mach['usable_cpus']} usable CPUs):", "",
        _md_table(["", "median", "p99", "max", "mean", "paper (average)"], [[
            "time [ms]", _n(tm.get("median_ms")), _n(tm.get("p99_ms")), _n(tm.get("max_ms")), _n(tm.get("mean_ms")),
            fmt(tm["paper_average_ms"])]]), "",
        f"The paper's {fmt(tm['paper_average_ms'])} ms average (MATLAB R2019b, dual-core Intel Core i5 1.8 GHz) is "
        f"{_n(tm.get('paper_average_over_our_mean'))} times our mean. The machines and implementations (MATLAB vs the "
        "path in the controller summary above) differ, so only the order of magnitude compares.",
        "",
    ]
    lines += _differ_md(res)
    lines += [
        "## Raw results", "",
        "* `results.json`: every number of the tables, the claims, the findings and the settings.",
        "* `runs/<run>.npz` and `runs/<run>.csv` (+ the CSV's `.json` sidecar): the full log of each run "
        "(`flatmpc.simulation.SimulationResult.load` reads both).", "",
    ]
    return "\n".join(lines)

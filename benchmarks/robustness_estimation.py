"""Robustness with sensors and an estimator: run (or read) the sweep, summarize, plot.

    python benchmarks/robustness_estimation.py                       # run the sweep on 2 local Dask workers
    python benchmarks/robustness_estimation.py --results DIR          # summarize a finished sweep's DIR
    python benchmarks/robustness_estimation.py --n 20 --workers 2     # fewer plants (a quick look)

The sweep is ``benchmarks/sweep_robustness_estimation.toml``: the quarter car's highway_bump on 200
dispersed plants (ms +-20 %, kt +-10 %, cs and cns +-20 %), MPC-DF, DF-FF and NMPC-IPOPT, each with the
plant's exact state and road (``none``) and with the EKF on the model's sensors (``ekf``, sensor noise
from their declared densities, drawn per plant seed). Writes into ``benchmarks/results/``:

* ``robustness_estimation.txt`` / ``.json``: per controller and estimator the runs completed and
  diverged, the closed-loop cost J_plant (median, mean, 90th percentile; J with the v the applied input
  amounts to on the plant, one scale for all rows), comfort, road holding and travel (median RMS), the
  soft travel limit's violations (runs with any, samples, largest excess), the estimate's 3-sigma share
  and NEES, the controller's and the estimator's step time; the per-plant comparisons the issue asks
  for (MPC-DF's travel violations against NMPC's on the same plant and estimator; each controller's
  cost with estimated against exact states);
* ``robustness_estimation_pareto.png``: comfort against travel and against tire load, every run;
* ``robustness_estimation_box.png``: box plots of comfort, tire load, travel and J_plant per
  controller and estimator.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPEC = HERE / "sweep_robustness_estimation.toml"
OUT = HERE / "results"
METRICS = ("chassis_acceleration_rms", "tire_deflection_rms", "suspension_deflection_rms", "J_plant")


def _config(table):
    t = table.copy()
    t["config"] = t["controller"] + " / " + t["estimator"].fillna("none")
    return t


def summarize(table) -> tuple[str, dict]:
    """The text report and its data (module docstring)."""
    t = _config(table)
    rows, data = [], {}
    lim = "suspension_deflection"
    for cfg, g in t.groupby("config", sort=False):
        ok = g[g["outcome"] == "completed"]
        viol = ok[f"{lim}_limit_violations"] if f"{lim}_limit_violations" in ok else ok.iloc[:, :0]
        d = {
            "runs": len(g),
            "completed": len(ok),
            "diverged": int((g["outcome"] == "diverged").sum()),
            "errors": int((g["outcome"] == "error").sum()),
            "J_plant_median": float(ok["J_plant"].median()),
            "J_plant_mean": float(ok["J_plant"].mean()),
            "J_plant_p90": float(ok["J_plant"].quantile(0.9)),
            "comfort_rms_median": float(ok["chassis_acceleration_rms"].median()),
            "tire_deflection_rms_median": float(ok["tire_deflection_rms"].median()),
            "travel_rms_median": float(ok["suspension_deflection_rms"].median()),
            "travel_violation_runs": int((viol > 0).sum()),
            "travel_violation_samples": int(viol.sum()),
            "travel_excess_max": float(ok[f"{lim}_limit_excess"].max()),
            "step_median_us": 1e6 * float(ok["step_time_median"].median()),
        }
        if "est_within_3sigma" in ok and ok["est_within_3sigma"].notna().any():
            d["est_within_3sigma_median"] = float(ok["est_within_3sigma"].median())
            d["est_nees_median"] = float(ok["est_nees"].median())
            d["estimator_step_median_us"] = 1e6 * float(ok["estimator_step_median"].median())
            d["estimator_step_p99_us"] = 1e6 * float(ok["estimator_step_p99"].median())
        data[cfg] = d
    keys = list(next(iter(data.values())).keys()) if data else []
    extra = sorted({k for d in data.values() for k in d} - set(keys))
    keys += extra
    width = max(len(c) for c in data) if data else 10
    head = f"{'':<28}" + "".join(f"{c:>{max(width, 14) + 2}}" for c in data)
    rows.append(head)
    for k in keys:
        vals = []
        for c in data:
            v = data[c].get(k)
            vals.append("-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v)))
        rows.append(f"{k:<28}" + "".join(f"{v:>{max(width, 14) + 2}}" for v in vals))
    # per plant: MPC-DF against NMPC on the same plant and estimator; estimated against exact per controller
    comp = {}
    key = ["seed"]
    for est in t["estimator"].fillna("none").unique():
        a = t[(t["controller"] == "mpc-df") & (t["estimator"] == est)].set_index(key)
        b = t[(t["controller"] == "nmpc-ipopt") & (t["estimator"] == est)].set_index(key)
        if len(a) and len(b):
            j = a.merge(b, left_index=True, right_index=True, suffixes=("_mpc", "_nmpc"))
            va, vb = j[f"{lim}_limit_violations_mpc"], j[f"{lim}_limit_violations_nmpc"]
            comp[f"mpc-df vs nmpc-ipopt ({est})"] = {
                "plants": len(j),
                "mpc_df_more_violation_samples": int((va > vb).sum()),
                "mpc_df_fewer_violation_samples": int((va < vb).sum()),
                "mpc_df_violation_samples_total": int(va.sum()),
                "nmpc_violation_samples_total": int(vb.sum()),
                "mpc_df_excess_max": float(j[f"{lim}_limit_excess_mpc"].max()),
                "nmpc_excess_max": float(j[f"{lim}_limit_excess_nmpc"].max()),
                "J_ratio_median": float((j["J_plant_mpc"] / j["J_plant_nmpc"]).median()),
            }
    for ctrl in t["controller"].unique():
        a = t[(t["controller"] == ctrl) & (t["estimator"] == "ekf")].set_index(key)
        b = t[(t["controller"] == ctrl) & (t["estimator"] == "none")].set_index(key)
        if len(a) and len(b):
            j = a.merge(b, left_index=True, right_index=True, suffixes=("_est", "_exact"))
            r = j["J_plant_est"] / j["J_plant_exact"]
            comp[f"{ctrl}: J estimated / J exact"] = {"plants": len(j), "median": float(r.median()),
                                                      "p10": float(r.quantile(0.1)), "p90": float(r.quantile(0.9))}
    rows.append("")
    for name, d in comp.items():
        rows.append(f"{name}: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                            for k, v in d.items()))
    return "\n".join(rows), {"configs": data, "comparisons": comp}


def plots(table, out: Path, units: dict) -> list[Path]:
    """The Pareto and box figures (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import warnings

    import matplotlib.pyplot as plt

    from flatmpc.sweep.plots import plot_distributions, plot_pareto

    t = _config(table)
    t["controller"] = t["config"]  # one group per controller and estimator
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    with warnings.catch_warnings():  # no colour axis: matplotlib notes the unused colormap
        warnings.simplefilter("ignore", UserWarning)
        plot_pareto(t, "suspension_deflection_rms", "chassis_acceleration_rms", None, ax=axes[0], units=units)
        plot_pareto(t, "tire_deflection_rms", "chassis_acceleration_rms", None, ax=axes[1], units=units)
    axes[0].set_title("comfort against travel (red rings: per-configuration Pareto front)", fontsize=9)
    axes[1].set_title("comfort against tire load", fontsize=9)
    fig.tight_layout()
    paths = [out / "robustness_estimation_pareto.png"]
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig = plot_distributions(t, METRICS, units=units)
    paths.append(out / "robustness_estimation_box.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", type=Path, default=None, help="a finished sweep's folder (skip running it)")
    ap.add_argument("--n", type=int, default=None, help="plants (default: the spec's 200)")
    ap.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    ap.add_argument("--out", type=Path, default=OUT, help="where the report and figures go")
    args = ap.parse_args(argv)

    from flatmpc.model_loader import load_model
    from flatmpc.sweep import run_sweep
    from flatmpc.sweep.plots import column_units
    from flatmpc.sweep.runner import load_results
    from flatmpc.sweep.spec import load_spec

    t0 = time.perf_counter()
    if args.results is not None:
        table = load_results(args.results)
    else:
        text = SPEC.read_text()
        if args.n is not None:
            text = text.replace("n = 200 ", f"n = {args.n} ", 1)
        table = run_sweep(load_spec(text), Path(tempfile.mkdtemp(prefix="robust_est_")), workers=args.workers)
    wall = time.perf_counter() - t0
    report, data = summarize(table)
    args.out.mkdir(parents=True, exist_ok=True)
    units = column_units(load_model("quarter_car").system)
    units["J_plant"] = "-"
    paths = plots(table, args.out, units)
    header = (f"{SPEC.name}: {len(table)} runs, {int(table['seed'].nunique())} plants; "
              f"{'read from ' + str(args.results) if args.results else f'wall {wall:.0f} s on {args.workers} workers'}")
    (args.out / "robustness_estimation.txt").write_text(header + "\n" + report + "\n")
    (args.out / "robustness_estimation.json").write_text(json.dumps({"header": header, **data}, indent=1) + "\n")
    print(header)
    print(report)
    print("wrote", ", ".join(str(p) for p in [args.out / "robustness_estimation.txt", *paths]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

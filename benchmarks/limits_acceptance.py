"""Does MPC-DF meet the limits acceptance list? Measured against NMPC-IPOPT on the same problems.

Cases (systems of our own in ``tests/natural_models/`` and the quarter car):

* ``cstr``: exothermic CSTR (Arrhenius rate), the coolant temperature limit binding during a planned
  concentration change;
* ``tanh_motor``: DC motor with tanh friction, a 4 rad step under the soft speed limit |w| <= 8 rad/s
  (``speed_limit``);
* ``maglev``: magnetic levitation switched on at a coil current of 1 mA, where the decoupling nearly
  vanishes (``coil_start``);
* ``quarter_car/zoh`` and ``quarter_car/inner_loop``: the paper scenario with the soft travel limit
  ``suspension_deflection=-0.003:0.003`` (the command line's ``--limit``), under both input holds.

For each case and each Np (10, 20, 50) MPC-DF and NMPC-IPOPT run through :class:`flatmpc.Experiment`
(the scenario with that Np). Per run: the closed-loop cost J (as ``flatmpc compare`` computes it),
the soft limits' excess (samples beyond, largest), bounded or not, applied inputs outside their
limits or non-finite, fallbacks and event kinds, the step time (median, p99) and, for MPC-DF, the
iterations per step where the controller reports them (``iterations`` / ``last_iterations``; "n/a"
otherwise) and the QP solves per step (``n_qp``). ``flatmpc simulate`` runs as a subprocess for the
quarter-car cases and every case where a run was not bounded; its exit code and error line are kept.

Acceptance items, each PASS / FAIL with its threshold:

* A1 cost: J(MPC-DF) <= 1.10 J(NMPC-IPOPT);
* A2 soft excess: largest excess <= 1.10 x NMPC's + TOL and samples beyond <= 1.10 x NMPC's, with
  TOL = 1e-6 of the limit's width (a sample counts when its excess exceeds TOL);
* A3 bounded: no run where NMPC stays bounded and MPC-DF does not;
* A4 inputs: 0 applied MPC-DF inputs outside their limits or non-finite;
* A5 exit: every command-line run that left the divergence limit or was not bounded exits non-zero
  with an error line naming its cause;
* A6 timing: MPC-DF's step time (median, p99) and iterations per step reported.

A run is *bounded* when it stays inside the simulator's divergence limit and every state stays
within its declared range widened by the range's width on each side (the quarter car's chassis
within +-0.45 m, the levitated ball within 4 cm of the magnet). A case where NMPC-IPOPT itself is
not bounded is UNFAIR (reported, and the exit code is 1: the list cannot be judged on it).

    python benchmarks/limits_acceptance.py [--quick] [--np 10 20 50] [--out DIR] [--no-cli]

Writes ``DIR/limits_acceptance.md`` and ``DIR/limits_acceptance.json`` (default DIR:
``benchmarks/results``). Exit code 0 when every item passes, 1 otherwise. ``--quick`` shortens the
runs and uses Np = 10 and 20 (about 2 minutes on a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
NATURAL = ROOT / "tests" / "natural_models"
COST_FACTOR = 1.10
"""A1: MPC-DF's closed-loop cost at most this times NMPC-IPOPT's."""
EXCESS_FACTOR = 1.10
"""A2: MPC-DF's soft-limit excess (largest, samples) at most this times NMPC's."""
EXCESS_TOL = 1e-6
"""A2: excess below this share of the limit's width counts as none (solver tolerance)."""
CONTROLLERS = ("mpc-df", "nmpc-ipopt")
ITERATION_ATTRS = ("iterations", "last_iterations")
"""Attributes of the controller read after each step for its iterations in that step."""


@dataclass(frozen=True)
class Case:
    """One acceptance case: a model file, its scenario, overrides, and the runs' durations [s]."""

    name: str
    model: str
    scenario: str | None
    duration: float
    quick_duration: float
    input_hold: str | None = None
    limits: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    cli_always: bool = False

    def cli_args(self, duration: float) -> list[str]:
        """``flatmpc simulate`` arguments for MPC-DF on this case (the scenario's own Np)."""
        args = ["simulate", "--model", self.model, "--controller", "mpc-df", "--duration", f"{duration:g}"]
        if self.scenario is not None:
            args += ["--scenario", self.scenario]
        if self.input_hold is not None:
            args += ["--input-hold", self.input_hold]
        for k, (lo, hi) in self.limits.items():
            args += ["--limit", f"{k}={lo:g}:{hi:g}"]
        return args


QC_LIMIT = {"suspension_deflection": (-0.003, 0.003)}

CASES: tuple[Case, ...] = (
    Case("cstr", str(NATURAL / "cstr.py"), None, 90.0, 60.0),
    Case("tanh_motor", str(NATURAL / "tanh_motor.py"), "speed_limit", 1.0, 0.6),
    Case("maglev", str(NATURAL / "maglev.py"), "coil_start", 0.3, 0.2),
    Case("quarter_car/zoh", "quarter_car", None, 3.0, 3.0, "zoh", QC_LIMIT, cli_always=True),
    Case("quarter_car/inner_loop", "quarter_car", None, 3.0, 3.0, "inner_loop", QC_LIMIT, cli_always=True),
)


class _Probe:
    """A controller seen through: delegates everything, and records per step what it reports."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.iterations: list[float] = []
        self.qp_solves: list[int] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def reset(self) -> None:
        self._inner.reset()
        self.iterations.clear()
        self.qp_solves.clear()

    def step(self, t: float, x: np.ndarray, dbar: np.ndarray, preview: np.ndarray) -> np.ndarray:
        inner = self._inner
        before = getattr(inner, "n_qp", None)
        u = inner.step(t, x, dbar, preview)
        for a in ITERATION_ATTRS:
            it = getattr(inner, a, None)
            if isinstance(it, int | float | np.integer | np.floating):
                self.iterations.append(float(it))
                break
        if before is not None:
            self.qp_solves.append(int(inner.n_qp) - int(before))
        return u


def _flat_v(maps: Any, result: Any) -> np.ndarray:
    """v_k = flat_input(x_k, u_k, dbar_k) along a logged run, shape (N, nu) (as ``flatmpc compare``)."""
    N = result.n_steps
    if maps.n_dbar:
        dbar = result.d[:N, : maps.n_dbar_orders, :].reshape(N, -1)
    else:
        dbar = np.zeros((N, 0))
    p = np.tile(result.p.reshape(-1, 1), (1, N))
    v = maps.flat_input.map(N)(result.x[:N].T, result.u.T, dbar.T, p)
    return np.asarray(v, dtype=float).reshape(-1, N).T


def _bounded(exp: Any, result: Any, diverged: bool) -> tuple[bool, str]:
    """(bounded, why not): inside the divergence limit and each state within its widened range."""
    if diverged:
        return False, "left the divergence limit"
    from flatmpc.controllers.registry import region_exit

    out = region_exit(exp.system, result.x[: result.n_steps + 1])  # the criterion flatmpc simulate exits 1 on
    if out is None:
        return True, ""
    name, worst, lo, hi, unit = out
    return False, f"{name} reached {worst:.4g} {unit} (range {lo:g}..{hi:g})"


def run_one(exp: Any, name: str) -> dict[str, Any]:
    """One closed-loop run of controller ``name`` on ``exp``, measured (module docstring)."""
    from flatmpc.controllers.base import StepStatus
    from flatmpc.errors import DivergenceError
    from flatmpc.metrics import closed_loop_cost
    from flatmpc.scenario import Limits

    sc, system, lim = exp.scenario, exp.system, exp.limits
    t0 = time.perf_counter()
    probe = _Probe(exp.make_controller(name))
    build_s = time.perf_counter() - t0
    error = ""
    try:
        result = exp.run(probe)
        diverged = bool(result.metadata.get("diverged", False))
    except DivergenceError as exc:
        result, diverged, error = exc.result, True, str(exc)
    run_s = time.perf_counter() - t0 - build_s
    n = result.n_steps
    bounded, why = _bounded(exp, result, diverged)
    cost = math.nan
    if n:
        cost = float(closed_loop_cost(result, sc.cost.Q_matrix(system.state_names) + 0.0,
                                      sc.cost.R_matrix(system.nu), v=_flat_v(exp.maps, result),
                                      quantity_weights=dict(sc.cost.quantities), reference=sc.reference,
                                      maps=exp.maps))
    u = result.u[:n]
    nonfinite_u = int(np.sum(~np.isfinite(u).all(axis=1)))
    outside = int(np.sum(np.any((u < lim.u_lo) | (u > lim.u_hi), axis=1)))
    soft: dict[str, dict[str, float]] = {}
    for lname, kind, i, lo, hi in lim.soft:
        series = result.x[:n, i] if kind == "state" else result.q[:n, i]
        exc = np.maximum(np.maximum(series - hi, lo - series), 0.0)
        exc = np.where(np.isfinite(series), exc, np.inf)
        tol = EXCESS_TOL * Limits.soft_scale(lo, hi)
        soft[lname] = {"largest": float(np.max(exc, initial=0.0)), "samples": int(np.sum(exc > tol)), "tol": tol}
    kinds = Counter(e.kind for e in result.events)
    st = np.asarray(result.step_time[:n], dtype=float)
    return {
        "controller": name, "Np": int(sc.Np), "n_steps": int(n), "steps_planned": round(sc.duration / sc.Ts),
        "cost": cost, "bounded": bounded, "unbounded_why": why, "diverged": diverged, "error": error,
        "soft": soft, "inputs_outside": outside, "inputs_nonfinite": nonfinite_u,
        "fallbacks": int(np.sum(result.status == int(StepStatus.FALLBACK))),
        "events": dict(sorted(kinds.items())),
        "step_median_ms": 1e3 * float(np.median(st)) if n else math.nan,
        "step_p99_ms": 1e3 * float(np.percentile(st, 99)) if n else math.nan,
        "iterations_median": float(np.median(probe.iterations)) if probe.iterations else None,
        "iterations_p99": float(np.percentile(probe.iterations, 99)) if probe.iterations else None,
        "iterations_max": float(np.max(probe.iterations)) if probe.iterations else None,
        "qp_solves_mean": float(np.mean(probe.qp_solves)) if probe.qp_solves else None,
        "qp_solves_max": int(np.max(probe.qp_solves)) if probe.qp_solves else None,
        "build_s": build_s, "run_s": run_s,
    }


def run_case(case: Case, horizons: Sequence[int], quick: bool, progress: Any = print) -> dict[str, Any]:
    """Every controller at every Np on one case (the maps derived once)."""
    from flatmpc.experiment import Experiment

    duration = case.quick_duration if quick else case.duration
    base = Experiment.from_model(case.model, scenario=case.scenario, duration=duration,
                                 input_hold=case.input_hold, limits=dict(case.limits) or None)
    runs = []
    for Np in horizons:
        exp = replace(base, scenario=replace(base.scenario, Np=int(Np)))
        for c in CONTROLLERS:
            r = run_one(exp, c)
            runs.append(r)
            progress(f"  {case.name} Np={Np} {c}: {r['n_steps']} steps in {r['run_s']:.1f} s, J = {r['cost']:.6g}, "
                     f"{'bounded' if r['bounded'] else 'NOT bounded (' + (r['unbounded_why']) + ')'}, "
                     f"fallbacks {r['fallbacks']}")
    model = case.model.replace(str(ROOT) + os.sep, "")
    return {"case": case.name, "model": model, "scenario": case.scenario or "default",
            "duration": duration, "input_hold": base.scenario.input_hold, "limits": base.limits.describe(),
            "runs": runs}


def run_cli(case: Case, duration: float, timeout: float = 600.0) -> dict[str, Any]:
    """``flatmpc simulate`` for MPC-DF on the case: exit code and the error line."""
    args = case.cli_args(duration)
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "flatmpc", *args], capture_output=True, text=True,
                           timeout=timeout, env=env, cwd=ROOT)
        code, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired:
        code, out, err = None, "", f"timed out after {timeout:g} s"
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    return {"case": case.name, "command": "flatmpc " + " ".join(args).replace(str(ROOT) + "/", ""),
            "exit_code": code, "error_line": lines[-1] if lines else "",
            "summary": next((ln for ln in out.splitlines() if " over road " in ln), ""),
            "wall_s": time.perf_counter() - t0}


def _ratio(a: float, b: float) -> float:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else math.nan


def judge(cases: list[dict[str, Any]], cli: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The acceptance items per case and Np: ``{"item", "case", "Np", "passed", "detail"}``."""
    items: list[dict[str, Any]] = []

    def add(item: str, case: str, Np: int | None, passed: bool | None, detail: str) -> None:
        items.append({"item": item, "case": case, "Np": Np, "passed": passed, "detail": detail})

    for c in cases:
        by = {(r["Np"], r["controller"]): r for r in c["runs"]}
        for Np in sorted({r["Np"] for r in c["runs"]}):
            df, nm = by[(Np, "mpc-df")], by[(Np, "nmpc-ipopt")]
            name = c["case"]
            if not nm["bounded"]:
                add("fair", name, Np, False, f"UNFAIR: NMPC-IPOPT not bounded ({nm['unbounded_why']})")
            ratio = _ratio(df["cost"], nm["cost"])
            if nm["bounded"]:
                add("A1 cost", name, Np, bool(df["bounded"] and ratio <= COST_FACTOR),
                    f"J ratio {ratio:.4g} (<= {COST_FACTOR:g})" + ("" if df["bounded"] else ", MPC-DF not bounded"))
                for lname, s in df["soft"].items():
                    ns = nm["soft"][lname]
                    ok = (s["largest"] <= EXCESS_FACTOR * ns["largest"] + s["tol"]
                          and s["samples"] <= EXCESS_FACTOR * ns["samples"])
                    add("A2 soft excess", name, Np, ok,
                        f"{lname}: MPC-DF {s['samples']} samples, {s['largest']:.3g}; NMPC {ns['samples']}, "
                        f"{ns['largest']:.3g} (<= 1.1x + {s['tol']:.2g})")
                add("A3 bounded", name, Np, bool(df["bounded"]),
                    "bounded" if df["bounded"] else f"MPC-DF not bounded ({df['unbounded_why']}), NMPC bounded")
            bad = df["inputs_outside"] + df["inputs_nonfinite"]
            add("A4 inputs", name, Np, bad == 0,
                f"{df['inputs_outside']} outside, {df['inputs_nonfinite']} non-finite (== 0)")
            its = df["iterations_median"]
            add("A6 timing", name, Np, its is not None and math.isfinite(df["step_median_ms"]),
                f"median {df['step_median_ms']:.3g} ms, p99 {df['step_p99_ms']:.3g} ms, iterations/step "
                + ("n/a (the controller reports none)" if its is None else
                   f"median {its:g}, p99 {df['iterations_p99']:g}"))
    for r in cli:
        must_fail = r["must_fail"]
        code = r["exit_code"]
        ok = (code not in (0, None) and bool(r["error_line"])) if must_fail else code is not None
        add("A5 exit", r["case"], r["Np"], ok,
            f"exit {code}" + (f", {r['error_line'][:160]}" if r["error_line"] else ", no error line")
            + (f" (API run: {r['why']})" if must_fail else " (API run bounded)"))
    return items


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        a = abs(v)
        return f"{v:.{digits}g}" if a == 0 or 1e-3 <= a < 1e6 else f"{v:.2e}"
    return str(v)


def _soft_cell(r: dict[str, Any]) -> str:
    if not r["soft"]:
        return "-"
    return "; ".join(f"{s['samples']}, {_fmt(s['largest'], 3)}" for s in r["soft"].values())


def report_markdown(data: dict[str, Any]) -> str:
    """The report: header, one table of runs, the CLI checks, the acceptance items."""
    lines = [
        "# MPC-DF limits acceptance", "",
        f"{data.get('label', '')}; {data['when']}; load {data['load']}; {data['machine']}; "
        f"{'quick' if data['quick'] else 'full'} run, "
        f"Np = {', '.join(str(n) for n in data['horizons'])}; wall {data['wall_s']:.0f} s.", "",
        "Soft excess: samples beyond the limit (excess > 1e-6 of its width), largest excess [unit]. Bounded: inside "
        "the divergence limit and every state within its range widened by its width. Inputs: applied inputs "
        "outside their limits / non-finite. Iterations per step: what the controller reports (n/a: none); QP "
        "solves: MPC-DF's QP solves per step (mean / max).", "",
        "| case | Np | controller | J | J ratio | soft excess | bounded | inputs out/nonfinite | fallbacks | events "
        "| step median / p99 [ms] | iterations/step | QP solves/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in data["cases"]:
        by = {(r["Np"], r["controller"]): r for r in c["runs"]}
        for r in c["runs"]:
            nm = by[(r["Np"], "nmpc-ipopt")]
            ratio = _fmt(_ratio(r["cost"], nm["cost"])) if r["controller"] == "mpc-df" else ""
            b = "yes" if r["bounded"] else "NO: " + (r["error"].split(". ")[0] if r["error"] else r["unbounded_why"])
            ev = ", ".join(f"{k} {v}" for k, v in r["events"].items()) or "-"
            it = "n/a" if r["iterations_median"] is None else f"{_fmt(r['iterations_median'])} / " \
                                                               f"{_fmt(r['iterations_p99'])}"
            qs = "-" if r["qp_solves_mean"] is None else f"{r['qp_solves_mean']:.2f} / {r['qp_solves_max']}"
            lines.append(
                f"| {c['case']} | {r['Np']} | {r['controller']} | {_fmt(r['cost'])} | {ratio} | {_soft_cell(r)} | {b} "
                f"| {r['inputs_outside']}/{r['inputs_nonfinite']} | {r['fallbacks']} | {ev} "
                f"| {_fmt(r['step_median_ms'], 3)} / {_fmt(r['step_p99_ms'], 3)} "
                f"| {it if r['controller'] == 'mpc-df' else ''} | {qs if r['controller'] == 'mpc-df' else ''} |")
    lines += ["", "Cases:", ""]
    for c in data["cases"]:
        lines.append(f"* {c['case']}: model {Path(c['model']).name}, scenario {c['scenario']}, {c['duration']:g} s, "
                     f"input hold {c['input_hold']}, limits: {c['limits']}")
    if data["cli"]:
        lines += ["", "## Command line (`flatmpc simulate`, MPC-DF, the scenario's Np)", "",
                  "API twin: the same run through the API (bounded, or why not).", "",
                  "| case | command | Np | API twin | exit | error line |", "|---|---|---|---|---|---|"]
        for r in data["cli"]:
            twin = "bounded" if not r["must_fail"] else f"NOT bounded: {r['why']}"
            lines.append(f"| {r['case']} | `{r['command']}` | {r['Np']} | {twin} | {r['exit_code']} "
                         f"| {r['error_line'][:240] or '-'} |")
    lines += ["", "## Acceptance", "", "| item | case | Np | result | detail |", "|---|---|---|---|---|"]
    for it in data["items"]:
        lines.append(f"| {it['item']} | {it['case']} | {it['Np'] if it['Np'] is not None else '-'} | "
                     f"{'PASS' if it['passed'] else 'FAIL'} | {it['detail']} |")
    failed = [it for it in data["items"] if not it["passed"]]
    summary = Counter(it["item"] for it in failed)
    lines += ["", f"**{'PASS' if not failed else 'FAIL'}**: {len(data['items']) - len(failed)} of "
              f"{len(data['items'])} items pass" + ("" if not failed else "; failing: " + ", ".join(
                  f"{k} x{v}" for k, v in sorted(summary.items()))), ""]
    return "\n".join(lines)


def run(horizons: Sequence[int], quick: bool, cli: bool = True, cases: Sequence[Case] = CASES,
        progress: Any = print) -> dict[str, Any]:
    """Every case, the command-line checks and the judgement, as one JSON-friendly dict."""
    from flatmpc.bench.machine import machine_info

    t0 = time.perf_counter()
    results = [run_case(c, horizons, quick, progress) for c in cases]
    cli_runs = []
    if cli:
        for case, res in zip(cases, results, strict=True):
            bad = [r for r in res["runs"] if r["controller"] == "mpc-df" and not r["bounded"]]
            if not (case.cli_always or bad):
                continue
            r = run_cli(case, res["duration"])
            # the command line runs the scenario's Np; its API twin says whether it must fail
            twin = cli_twin(case, res, quick)
            r["Np"], r["must_fail"] = twin["Np"], not twin["bounded"]
            r["why"] = twin["unbounded_why"]
            r["twin"] = twin
            cli_runs.append(r)
            progress(f"  CLI {case.name}: exit {r['exit_code']} {r['error_line'][:120]}")
    m = machine_info()
    data = {
        "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        "machine": f"{m.cpu_model}, {m.usable_cpus} usable cores",
        "quick": quick, "horizons": list(horizons), "cases": results, "cli": cli_runs,
        "thresholds": {"cost_factor": COST_FACTOR, "excess_factor": EXCESS_FACTOR, "excess_tol": EXCESS_TOL},
        "wall_s": time.perf_counter() - t0,
    }
    data["items"] = judge(results, cli_runs)
    data["passed"] = all(it["passed"] for it in data["items"])
    return data


def cli_twin(case: Case, res: dict[str, Any], quick: bool) -> dict[str, Any]:
    """MPC-DF at the scenario's own Np through the API (the run the command line makes)."""
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(case.model, scenario=case.scenario, duration=res["duration"],
                                input_hold=case.input_hold, limits=dict(case.limits) or None)
    same = [r for r in res["runs"] if r["controller"] == "mpc-df" and r["Np"] == exp.scenario.Np]
    return same[0] if same else run_one(exp, "mpc-df")


def _git_head() -> str:
    """``main at <commit>`` of this checkout (with `` + local changes`` when the tree is dirty), or "unknown"."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=ROOT, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"commit {head}" + (" + local changes" if dirty else "") if head else "unknown"


def write(data: dict[str, Any], out: Path) -> list[Path]:
    """``out/limits_acceptance.md`` and ``.json`` (whole files)."""
    from flatmpc.simulation.files import atomic_write_text, finite_json

    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "limits_acceptance.md", out / "limits_acceptance.json"
    atomic_write_text(md, report_markdown(data))
    atomic_write_text(js, json.dumps(finite_json(data), indent=2, allow_nan=False) + "\n")
    return [md, js]


def main(argv: list[str] | None = None) -> int:
    """Run the harness, print and write the report; 0 when every acceptance item passes, else 1."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs, Np = 10 and 20 (about 2 minutes)")
    ap.add_argument("--np", dest="horizons", type=int, nargs="+", default=None, help="horizons (default 10 20 50)")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"output folder (default {RESULTS})")
    ap.add_argument("--no-cli", action="store_true", help="skip the flatmpc simulate subprocess checks")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--label", default=None, help="what was measured, for the report (default: git HEAD)")
    a = ap.parse_args(argv)
    horizons = a.horizons or ([10, 20] if a.quick else [10, 20, 50])
    cases = CASES
    if a.cases:
        wanted = a.cases.split(",")
        unknown = [w for w in wanted if w not in {c.name for c in CASES}]
        if unknown:
            ap.error(f"unknown case {unknown[0]!r}; valid: {', '.join(c.name for c in CASES)}")
        cases = tuple(c for c in CASES if c.name in wanted)
    import warnings

    warnings.filterwarnings("ignore", category=RuntimeWarning)
    data = run(horizons, a.quick, cli=not a.no_cli, cases=cases)
    data["label"] = a.label or _git_head()
    text = report_markdown(data)
    print(text)
    for p in write(data, a.out):
        print(f"wrote {p}")
    return 0 if data["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""Cold-build cost of MPC-DF against the horizon Np: wall time, generated C size, peak memory.

For the quarter car's MPC-DF on the unconstrained default scenario (``default``) and on the
constrained ``highway_bump`` scenario, at each Np (default 5, 20, 100, 200), one measurement
runs in a **fresh Python process** with a **fresh, empty** ``FLATMPC_CACHE_DIR`` (a cold build:
every FastFunction generates and compiles its C). The worker process records

* ``experiment_s``: ``Experiment.from_model(...)`` wall time [s];
* ``build_s``: ``exp.make_controller("mpc-df", Np=N)`` wall time [s] (code generation, the C
  compiler, loading); ``warm_build_s``: the same construction again in the same process, now
  from the cache (generation and loading, no compiler);
* the C files the build left in ``<cache>/compiled/`` (per file: the CasADi Function it holds
  and its size [bytes]) and the shared objects' sizes;
* peak resident memory [MiB] after the build, of the worker itself (``getrusage(RUSAGE_SELF)``)
  and of its largest finished child, i.e. the C compiler (``RUSAGE_CHILDREN``; ``ru_maxrss``
  is in KiB on Linux);
* the correctness check: a closed loop of ``--steps`` steps (default 50) through
  ``exp.run(ctrl)`` with finite states and inputs, the controller reporting
  ``fast_mode == "compiled"`` (``--fast-mode buffer`` expects ``"buffer"``) and no FALLBACK step.

A worker running longer than ``--timeout`` seconds is killed with its process group (the
compiler with it) and its case recorded as failed; its cache folder is removed in every case.

    python benchmarks/bench_build_np.py [--horizons 5,20,100,200] [--scenarios default,highway_bump]
                                        [--steps 50] [--timeout 1800] [--quick] [--out DIR]

``--quick`` is Np = 5 and 20. With ``--out DIR`` the table and the JSON (schema
``flatmpc-bench-build-np/1``) are written to ``DIR/bench_build_np.{txt,json}``; else printed only.
Exit code 0 when every case passes its check, 1 otherwise. Do not run the large horizons on a
shared machine while others measure: the build of one case can use several GB and both cores.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCHEMA = "flatmpc-bench-build-np/1"
_FN_NAME = re.compile(r"compiled CasADi function '([^']+)'")
_SCENARIOS = ("default", "highway_bump")


# ---------------------------------------------------------------------------------------------
# worker: one cold build in this (fresh) process


def _experiment(scenario: str, duration: float | None = None):
    from flatmpc.experiment import Experiment

    kw = {} if scenario == "default" else {"scenario": scenario}
    return Experiment.from_model("quarter_car", duration=duration, **kw)


def _c_files(cache: Path) -> list[dict]:
    """Every generated C file in the cache: name, CasADi Function, bytes (largest first)."""
    rows = []
    for c in sorted((cache / "compiled").glob("fn_*.c")):
        text = c.read_text(errors="replace")
        names = _FN_NAME.findall(text[-4000:]) or _FN_NAME.findall(text)
        so = c.with_suffix(".so")
        rows.append({"file": c.name, "function": names[0] if names else None, "bytes": c.stat().st_size,
                     "so_bytes": so.stat().st_size if so.exists() else None})
    return sorted(rows, key=lambda r: -r["bytes"])


def _peak_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # KiB on Linux


def worker(scenario: str, Np: int, steps: int, fast_mode: str) -> dict:
    """One measurement (module docstring); the cache is ``$FLATMPC_CACHE_DIR`` (set by the parent)."""
    import numpy as np

    from flatmpc.compiled import codegen
    from flatmpc.controllers.base import StepStatus

    cache = codegen.cache_dir()
    t0 = time.perf_counter()
    exp0 = _experiment(scenario)
    exp = _experiment(scenario, duration=steps * exp0.scenario.Ts)
    t1 = time.perf_counter()
    ctrl = exp.make_controller("mpc-df", Np=Np, fast_mode=fast_mode)
    t2 = time.perf_counter()
    rss_self, rss_children = _peak_mib(resource.RUSAGE_SELF), _peak_mib(resource.RUSAGE_CHILDREN)
    files = _c_files(cache)
    compiled = int(codegen.stats["compiled"])
    t3 = time.perf_counter()
    exp.make_controller("mpc-df", Np=Np, fast_mode=fast_mode)
    warm = time.perf_counter() - t3
    res = exp.run(ctrl)
    finite = bool(np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u)))
    status = {st.name: int(np.sum(res.status == int(st))) for st in StepStatus}
    expected_mode = "buffer" if fast_mode == "buffer" else "compiled"
    failed = []
    if not finite:
        failed.append("not finite")
    if ctrl.fast_mode != expected_mode:
        failed.append(f"fast_mode {ctrl.fast_mode}")
    if status.get("FALLBACK", 0):
        failed.append("fallbacks")
    if len(res.u) != steps:
        failed.append(f"{len(res.u)} of {steps} steps")
    return {
        "scenario": scenario, "Np": Np, "fast_mode_asked": fast_mode, "fast_mode": ctrl.fast_mode,
        "experiment_s": t1 - t0, "build_s": t2 - t1, "warm_build_s": warm,
        "c_files": files, "c_total_bytes": sum(r["bytes"] for r in files),
        "c_largest_bytes": max((r["bytes"] for r in files), default=0), "shared_objects_built": compiled,
        "peak_rss_self_mib": rss_self, "peak_rss_children_mib": rss_children,
        "check": {"passed": not failed, "failed": failed, "steps": len(res.u), "finite": finite,
                  "status_counts": status},
    }


# ---------------------------------------------------------------------------------------------
# parent: one fresh process and cache per case


def run_case(scenario: str, Np: int, steps: int, fast_mode: str, timeout: float) -> dict:
    """Run :func:`worker` in a fresh process with a fresh cache; a failed record on error or timeout."""
    cache = Path(tempfile.mkdtemp(prefix=f"flatmpc_build_np{Np}_"))
    env = {k: v for k, v in os.environ.items() if k != "FLATMPC_FAST_MODE"}
    env["FLATMPC_CACHE_DIR"] = str(cache)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--scenarios", scenario,
           "--horizons", str(Np), "--steps", str(steps), "--fast-mode", fast_mode]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        why = None if proc.returncode == 0 else f"worker exit {proc.returncode}: {err.strip()[-600:]}"
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        why = f"killed after the {timeout:g} s timeout"
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    wall = time.perf_counter() - t0
    if why is None:
        try:
            rec = json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            why = f"no result from the worker: {out.strip()[-300:]} {err.strip()[-300:]}"
    if why is not None:
        rec = {"scenario": scenario, "Np": Np, "fast_mode_asked": fast_mode,
               "check": {"passed": False, "failed": [why]}}
    rec["process_wall_s"] = wall
    return rec


def table(rows: list[dict]) -> str:
    """The printed table (sizes in MB = 10**6 bytes, memory in MiB)."""
    head = (f"{'scenario':13s} {'Np':>4s} {'build s':>8s} {'warm s':>7s} {'C files':>7s} {'C total MB':>10s} "
            f"{'largest MB':>10s} {'RSS MiB':>8s} {'cc RSS MiB':>10s} {'mode':>8s}  check")
    lines = [head]
    for r in rows:
        ok = "ok" if r["check"]["passed"] else "FAIL: " + "; ".join(r["check"]["failed"])
        if "build_s" not in r:
            lines.append(f"{r['scenario']:13s} {r['Np']:>4d} {'-':>8s} {'-':>7s} {'-':>7s} {'-':>10s} {'-':>10s} "
                         f"{'-':>8s} {'-':>10s} {'-':>8s}  {ok}")
            continue
        lines.append(
            f"{r['scenario']:13s} {r['Np']:>4d} {r['build_s']:8.2f} {r['warm_build_s']:7.2f} {len(r['c_files']):>7d} "
            f"{r['c_total_bytes'] / 1e6:10.3f} {r['c_largest_bytes'] / 1e6:10.3f} {r['peak_rss_self_mib']:8.0f} "
            f"{r['peak_rss_children_mib']:10.0f} {r['fast_mode']:>8s}  {ok}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the study (or, with ``--worker``, one case); returns the exit code."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--horizons", default="5,20,100,200", help="comma-separated Np values (default 5,20,100,200)")
    ap.add_argument("--scenarios", default=",".join(_SCENARIOS), help="comma-separated: default, highway_bump")
    ap.add_argument("--quick", action="store_true", help="Np = 5 and 20 only")
    ap.add_argument("--steps", type=int, default=50, help="closed-loop steps of the check (default 50)")
    ap.add_argument("--fast-mode", default="auto", choices=("auto", "compiled", "buffer"))
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per case before it is killed")
    ap.add_argument("--out", type=Path, default=None, help="folder for bench_build_np.{json,txt} (default: print only)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    horizons = [5, 20] if a.quick else [int(h) for h in a.horizons.split(",") if h.strip()]
    scenarios = [s.strip() for s in a.scenarios.split(",") if s.strip()]
    bad = [s for s in scenarios if s not in _SCENARIOS]
    if bad or not horizons or min(horizons) < 1 or a.steps < 1:
        ap.error(f"expected scenarios among {', '.join(_SCENARIOS)}, Np >= 1 and steps >= 1; received "
                 f"scenarios {scenarios}, horizons {horizons}, steps {a.steps}")
    if a.worker:
        print(json.dumps(worker(scenarios[0], horizons[0], a.steps, a.fast_mode), default=float))
        return 0

    from flatmpc.bench import machine_info

    m0 = machine_info()
    print(f"machine: {m0.summary()}")
    t_all = time.perf_counter()
    rows = []
    for scenario in scenarios:
        for Np in horizons:
            r = run_case(scenario, Np, a.steps, a.fast_mode, a.timeout)
            rows.append(r)
            print(table([r]).splitlines()[1], flush=True)
    m1 = machine_info()
    text = "\n".join([
        "MPC-DF cold build against Np (quarter car; one fresh process and empty cache per case)",
        f"machine at start: {m0.summary()}", f"machine at end:   {m1.summary()}", "", table(rows), "",
        "build s: make_controller with an empty cache; warm s: the same construction again, from the cache;",
        "C MB: generated C files left in the cache (10**6 bytes); RSS: peak of the process / of its largest",
        f"finished child (the C compiler), MiB; check: {a.steps} closed-loop steps finite, fast_mode, no fallback.",
    ])
    print("\n" + text)
    passed = all(r["check"]["passed"] for r in rows)
    doc = {"schema": SCHEMA, "kind": "build_np", "model": "quarter_car", "controller": "mpc-df",
           "scenarios": scenarios, "horizons": horizons, "steps": a.steps, "fast_mode": a.fast_mode,
           "timeout_s": a.timeout, "machine_start": m0.as_dict(), "machine_end": m1.as_dict(),
           "passed": passed, "wall_s": time.perf_counter() - t_all, "rows": rows}
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bench_build_np.txt").write_text(text + "\n")
        (a.out / "bench_build_np.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=float) + "\n")
        print(f"wrote {a.out / 'bench_build_np.json'}, {a.out / 'bench_build_np.txt'}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())

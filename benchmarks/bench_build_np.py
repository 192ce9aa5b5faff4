"""Cold and warm build of MPC-DF's C step against the horizon Np: wall time, what is compiled, peak memory.

Cases (``--cases``, default below) are ``model:scenario:Np[:engine]``; the default is the quarter
car's ``highway_bump`` (actuator limits, soft travel rows) at Np = 20, 50, 200 with ``engine="c"``
(the C step with rows; a case whose C step cannot be built fails) and the half car's scenario (MIMO,
both axles limited) at Np = 40 with ``engine="auto"`` (its options, the hold re-discretized at the
measured state, keep the Python step where the C step with rows does not take them; the record
says which step ran, ``engine_reason``). Per case and repetition (``--repeat``):

1. a **fresh Python process** with a **private, empty** compile cache (``FLATMPC_CACHE_DIR`` set
   to a new temporary folder, so no one else's cache is touched) builds the controller: the
   **cold** build ``build_s`` (``exp.make_controller("mpc-df", Np=N, engine=...)``: code
   generation, every compile, loading); then the same construction again in that process
   (``warm_inproc_s``: libraries already loaded);
2. a second fresh process on the **same** cache builds it again: the **warm** build ``warm_s``
   (generation and loading, no compiler);
3. the cache folder is removed.

The cold worker records every build the compiled layer made (``flatmpc.compiled.codegen.build_log``:
what, source bytes, seconds, separately cached objects compiled, thread), the cache's files (bytes
of the libraries' C, of the separately cached objects' C), and the **peak memory of the process
tree** during the build: the worker's RSS plus that of every descendant alive at the same instant
(the compilers, several at once), sampled every 20 ms from ``/proc``, as well as
``getrusage``'s peaks (self; largest finished child). Both workers check correctness: a closed loop
of ``--steps`` steps (default 30) with the C step, finite, no FALLBACK, whose inputs equal those of
the Python reference step (``engine="python"``, the same controller otherwise) to ``--rtol``
(default 1e-9) relative to the largest |u|; the warm build's inputs must equal the cold build's
bit for bit.

``--concurrent`` builds inside :func:`flatmpc.compiled.concurrent_builds` (what a constructor
decorated with it does: its FastFunctions compile in the background, at most ``FLATMPC_CC_JOBS``
at once). The machine's load is recorded at the start and end (``flatmpc.bench.machine_info``) and
per case (``os.getloadavg`` before the cold build).

    python benchmarks/bench_build_np.py [--cases quarter_car:highway_bump:200,...] [--repeat 3]
        [--steps 30] [--concurrent] [--quick] [--timeout 1800] [--out DIR]

``--quick`` is quarter_car:highway_bump:20 and half_car:default:40:auto. With ``--out DIR`` the table
and the JSON (schema ``flatmpc-bench-build-np/2``) go to ``DIR/bench_build_np[_concurrent].{txt,json}``.
Exit code 0 when every case passes its check, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SCHEMA = "flatmpc-bench-build-np/2"
DEFAULT_CASES = ("quarter_car:highway_bump:20", "quarter_car:highway_bump:50", "quarter_car:highway_bump:200",
                 "half_car:default:40:auto")
QUICK_CASES = ("quarter_car:highway_bump:20", "half_car:default:40:auto")
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


# ---------------------------------------------------------------------------------------------
# worker: one build in this (fresh) process


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and every descendant now (Linux /proc; 0 for a process gone meanwhile)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/statm") as fh:
                total += int(fh.read().split()[1]) * _PAGE
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo.extend(int(c) for c in fh.read().split())
        except (OSError, ValueError):
            continue
    return total


class _PeakSampler:
    """The largest :func:`_tree_rss` of this process, sampled every ``period`` seconds while running."""

    def __init__(self, period: float = 0.02) -> None:
        self.peak, self._period = 0, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _tree_rss(os.getpid()))
            self._stop.wait(self._period)

    def __enter__(self) -> _PeakSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _tree_rss(os.getpid()))


def _experiment(model: str, scenario: str, steps: int):
    from flatmpc.experiment import Experiment

    kw = {} if scenario == "default" else {"scenario": scenario}
    exp0 = Experiment.from_model(model, **kw)
    return Experiment.from_model(model, duration=steps * exp0.scenario.Ts, **kw)


def _cache_files(cache: Path) -> dict:
    root = cache / "compiled"
    libs = sorted(root.glob("fn_*.c"), key=lambda p: -p.stat().st_size)
    objs = sorted(root.glob("obj_*.c"), key=lambda p: -p.stat().st_size)
    return {"libraries": len(libs), "library_c_bytes": sum(p.stat().st_size for p in libs),
            "largest_library_c_bytes": libs[0].stat().st_size if libs else 0,
            "objects": len(objs), "object_c_bytes": sum(p.stat().st_size for p in objs)}


def _closed_loop(exp, ctrl) -> tuple[list, dict, bool]:
    import numpy as np

    from flatmpc.controllers.base import StepStatus

    res = exp.run(ctrl)
    finite = bool(np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u)))
    status = {st.name: int(np.sum(res.status == int(st))) for st in StepStatus}
    return np.asarray(res.u).tolist(), status, finite


def worker(model: str, scenario: str, Np: int, engine: str, steps: int, concurrent: bool, rtol: float,
           reference_u: list | None) -> dict:
    """One build (module docstring); the cache is ``$FLATMPC_CACHE_DIR`` (set by the parent)."""
    import contextlib

    import numpy as np

    from flatmpc.compiled import codegen

    cache = codegen.cache_dir()
    exp = _experiment(model, scenario, steps)
    block = contextlib.nullcontext()
    if concurrent:
        from flatmpc.compiled import concurrent_builds

        block = concurrent_builds()
    load = os.getloadavg()[0]
    with _PeakSampler() as sampler:
        c0, t0 = os.times(), time.perf_counter()
        with block:
            ctrl = exp.make_controller("mpc-df", Np=Np, engine=engine)
        build, c1 = time.perf_counter() - t0, os.times()
    cpu_self = (c1[0] - c0[0]) + (c1[1] - c0[1])  # user + system [s]
    cpu_cc = (c1[2] - c0[2]) + (c1[3] - c0[3])  # the finished children: the compilers
    rss_self, rss_child = (resource.getrusage(w).ru_maxrss / 1024.0 for w in (resource.RUSAGE_SELF,
                                                                               resource.RUSAGE_CHILDREN))
    log = [dict(r) for r in getattr(codegen, "build_log", [])]  # (a tree before the build log: none)
    files = _cache_files(cache)
    t1 = time.perf_counter()
    exp.make_controller("mpc-df", Np=Np, engine=engine)
    warm_inproc = time.perf_counter() - t1
    u, status, finite = _closed_loop(exp, ctrl)
    failed = [] if finite else ["not finite"]
    if status.get("FALLBACK", 0):
        failed.append(f"{status['FALLBACK']} fallbacks")
    if len(u) != steps:
        failed.append(f"{len(u)} of {steps} steps")
    rec = {"model": model, "scenario": scenario, "Np": Np, "engine": engine, "concurrent": concurrent,
           "engine_reason": getattr(ctrl, "engine_reason", None), "load_1min": load,
           "build_s": build, "build_cpu_s": cpu_self + cpu_cc, "build_cpu_compilers_s": cpu_cc,
           "warm_inproc_s": warm_inproc, "builds": log,
           "compile_s_sum": sum(r["seconds"] for r in log),
           "objects_compiled": sum(r["objects_compiled"] for r in log), **files,
           "peak_tree_rss_mib": sampler.peak / 2**20, "peak_rss_self_mib": rss_self,
           "peak_rss_largest_child_mib": rss_child, "fast_mode": ctrl.fast_mode, "u": u}
    if reference_u is None:  # the cold worker: against the Python reference step
        ref = exp.make_controller("mpc-df", Np=Np, engine="python")
        u_ref, _, _ = _closed_loop(exp, ref)
        scale = max(float(np.max(np.abs(u_ref))), 1e-300)
        diff = float(np.max(np.abs(np.asarray(u) - np.asarray(u_ref)))) / scale
        rec["u_rel_diff_python"] = diff
        if not diff <= rtol:
            failed.append(f"u differs from the Python step by {diff:.2e} relative (> {rtol:g})")
    elif u != reference_u:
        failed.append("the warm build's inputs differ from the cold build's")
    rec["check"] = {"passed": not failed, "failed": failed, "steps": len(u), "status_counts": status}
    return rec


# ---------------------------------------------------------------------------------------------
# parent: fresh processes and a private cache per case


def _run_worker(args: list[str], env: dict, timeout: float) -> tuple[dict | None, str | None]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return None, f"killed after the {timeout:g} s timeout"
    if proc.returncode != 0:
        return None, f"worker exit {proc.returncode}: {err.strip()[-600:]}"
    try:
        return json.loads(out.strip().splitlines()[-1]), None
    except (ValueError, IndexError):
        return None, f"no result from the worker: {out.strip()[-300:]} {err.strip()[-300:]}"


def _parse(case: str) -> tuple[str, str, int, str] | None:
    """``(model, scenario, Np, engine)`` of ``model:scenario:Np[:engine]`` (engine "c" by default), or None."""
    parts = case.split(":")
    if len(parts) == 3:
        parts.append("c")
    if len(parts) != 4 or not parts[2].isdigit() or int(parts[2]) < 1 or parts[3] not in ("c", "auto", "python"):
        return None
    return parts[0], parts[1], int(parts[2]), parts[3]


def run_case(case: str, steps: int, concurrent: bool, rtol: float, timeout: float) -> dict:
    """Cold then warm build of one case in fresh processes on a private cache (module docstring)."""
    model, scenario, Np, engine = _parse(case)
    cache = Path(tempfile.mkdtemp(prefix="flatmpc_build_np_"))
    env = {k: v for k, v in os.environ.items() if k != "FLATMPC_FAST_MODE"}
    env["FLATMPC_CACHE_DIR"] = str(cache)
    base = ["--case", case, "--steps", str(steps), "--rtol", repr(rtol)] + (["--concurrent"] if concurrent else [])
    try:
        cold, why = _run_worker(base, env, timeout)
        warm = None
        if cold is not None:
            ref = cache / "cold_u.json"
            ref.write_text(json.dumps(cold["u"]))
            warm, why = _run_worker([*base, "--reference-u", str(ref)], env, timeout)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    rec = {"case": case, "model": model, "scenario": scenario, "Np": Np, "engine": engine, "concurrent": concurrent}
    if cold is None or warm is None:
        rec["check"] = {"passed": False, "failed": [why]}
        return rec
    cold.pop("u")
    rec.update(cold)
    rec["warm_s"] = warm["build_s"]
    rec["warm_peak_tree_rss_mib"] = warm["peak_tree_rss_mib"]
    rec["check"] = {"passed": cold["check"]["passed"] and warm["check"]["passed"],
                    "failed": cold["check"]["failed"] + [f"warm: {f}" for f in warm["check"]["failed"]],
                    "cold": cold["check"], "warm": warm["check"]}
    return rec


def _summary(reps: list[dict]) -> dict:
    ok = [r for r in reps if "build_s" in r]
    cold = [r["build_s"] for r in ok]
    return {"case": reps[0]["case"], "n": len(ok), "cold_median_s": statistics.median(cold) if cold else None,
            "cold_min_s": min(cold, default=None), "cold_max_s": max(cold, default=None),
            "cpu_median_s": statistics.median([r["build_cpu_s"] for r in ok]) if ok else None,
            "warm_median_s": statistics.median([r["warm_s"] for r in ok]) if ok else None,
            "peak_tree_rss_max_mib": max((r["peak_tree_rss_mib"] for r in ok), default=None),
            "loads": [round(r.get("load_1min", float("nan")), 2) for r in ok],
            "passed": all(r["check"]["passed"] for r in reps)}


def table(rows: list[dict]) -> str:
    """One line per repetition (times [s], sizes in MB = 10**6 bytes, memory in MiB)."""
    cols = ("case", "step", "load", "cold s", "cpu s", "cc cpu", "warm s", "libs", "objs", "lib C MB", "obj C MB",
            "cc sum s", "tree MiB", "u vs py")
    widths = (32, 4, 5, 7, 6, 6, 7, 4, 4, 8, 8, 8, 8, 8)

    def line(cells: list[str] | tuple[str, ...]) -> str:
        return " ".join(f"{c:{w}s}" if i == 0 else f"{c:>{w}s}" for i, (c, w) in enumerate(zip(cells, widths,
                                                                                                strict=True)))

    lines = [line(cols) + "  check"]
    for r in rows:
        ok = "ok" if r["check"]["passed"] else "FAIL: " + "; ".join(r["check"]["failed"])
        if "build_s" not in r:
            cells = [r["case"], *(["-"] * (len(cols) - 1))]
        else:
            cells = [r["case"], "C" if r.get("engine_reason") is None else "Py", f"{r['load_1min']:.2f}",
                     f"{r['build_s']:.2f}", f"{r.get('build_cpu_s', float('nan')):.2f}",
                     f"{r.get('build_cpu_compilers_s', float('nan')):.2f}", f"{r['warm_s']:.2f}",
                     str(r["libraries"]), str(r["objects"]),
                     f"{r['library_c_bytes'] / 1e6:.3f}", f"{r['object_c_bytes'] / 1e6:.3f}",
                     f"{r['compile_s_sum']:.2f}", f"{r['peak_tree_rss_mib']:.0f}",
                     f"{r.get('u_rel_diff_python', float('nan')):.1e}"]
        lines.append(line(cells) + f"  {ok}")
    return "\n".join(lines)


def builds_table(r: dict) -> str:
    """The builds of one cold case: what, bytes, seconds, objects compiled, thread."""
    lines = [f"  builds of {r['case']} (cold, load {r['load_1min']:.2f}):"]
    for b in r.get("builds", []):
        lines.append(f"    {b['seconds']:6.2f} s {b['bytes'] / 1e3:8.1f} kB  objects {b['objects_compiled']}  "
                     f"{b['thread'][:14]:14s} {b['what']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the study (or, with ``--worker``, one build); returns the exit code."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES), help="comma-separated model:scenario:Np")
    ap.add_argument("--quick", action="store_true", help=", ".join(QUICK_CASES))
    ap.add_argument("--repeat", type=int, default=1, help="cold + warm builds per case (default 1)")
    ap.add_argument("--steps", type=int, default=30, help="closed-loop steps of the check (default 30)")
    ap.add_argument("--rtol", type=float, default=1e-9, help="u against the Python step, relative (default 1e-9)")
    ap.add_argument("--concurrent", action="store_true", help="build inside flatmpc.compiled.concurrent_builds()")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per worker before it is killed")
    ap.add_argument("--out", type=Path, default=None, help="folder for the .json and .txt (default: print only)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--reference-u", type=Path, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    cases = list(QUICK_CASES) if a.quick else [c.strip() for c in a.cases.split(",") if c.strip()]
    bad = [c for c in cases if _parse(c) is None]
    if bad or a.steps < 1 or a.repeat < 1:
        ap.error(f"expected cases model:scenario:Np[:engine] with Np >= 1 and engine c, auto or python, steps >= 1, "
                 f"repeat >= 1; received cases "
                 f"{bad or cases}, steps {a.steps}, repeat {a.repeat}")
    if a.worker:
        ref = None if a.reference_u is None else json.loads(a.reference_u.read_text())
        print(json.dumps(worker(*_parse(a.case), a.steps, a.concurrent, a.rtol, ref), default=float))
        return 0

    from flatmpc.bench import machine_info

    m0 = machine_info()
    print(f"machine: {m0.summary()}")
    t_all = time.perf_counter()
    rows: list[dict] = []
    for case in cases:
        for _ in range(a.repeat):
            r = run_case(case, a.steps, a.concurrent, a.rtol, a.timeout)
            rows.append(r)
            print(table([r]).splitlines()[1], flush=True)
    m1 = machine_info()
    summaries = [_summary([r for r in rows if r["case"] == c]) for c in cases]
    mode = "inside concurrent_builds()" if a.concurrent else "as the constructor runs (no concurrent_builds block)"
    text = "\n".join([
        f"MPC-DF (C step) cold and warm build; fresh process and private empty cache per case; {mode}",
        f"machine at start: {m0.summary()}", f"machine at end:   {m1.summary()}", "", table(rows), "",
        "per case: cold median [min, max] s, its cpu s (median), warm median s, peak process-tree RSS MiB (max), "
        "1-min loads",
        *(f"  {s['case']:32s} {s['cold_median_s']:.2f} [{s['cold_min_s']:.2f}, {s['cold_max_s']:.2f}]  "
          f"cpu {s['cpu_median_s']:.2f}  "
          f"warm {s['warm_median_s']:.2f}  {s['peak_tree_rss_max_mib']:.0f} MiB  loads {s['loads']}"
          for s in summaries if s["n"]), "",
        *(builds_table(r) for r in rows if "builds" in r), "",
        "step: C (the C step) or Py (the Python step; engine_reason in the JSON says why);",
        "cold s: make_controller with an empty cache (cpu s: its user + system time, the compilers' included, less",
        "sensitive to the load than the wall time; cc cpu: the compilers' part); warm s: the same in a new process",
        "on the filled cache;",
        "libs/objs: shared objects / separately cached objects (flatmpc.compiled.objects) the build left; C MB: their",
        "sources; cc sum s: the compiled layer's build times added (they overlap when compiles run at once); tree MiB:",
        "peak RSS of the process and its compilers together; u vs py: largest |u - u_python| / max |u_python| over",
        f"{a.steps} closed-loop steps; check: finite, no fallback, u vs py <= {a.rtol:g}, warm u == cold u.",
    ])
    print("\n" + text)
    passed = all(r["check"]["passed"] for r in rows)
    doc = {"schema": SCHEMA, "kind": "build_np", "controller": "mpc-df", "cases": cases,
           "repeat": a.repeat, "steps": a.steps, "rtol": a.rtol, "concurrent": a.concurrent, "timeout_s": a.timeout,
           "machine_start": m0.as_dict(), "machine_end": m1.as_dict(), "passed": passed,
           "wall_s": time.perf_counter() - t_all, "summaries": summaries, "rows": rows}
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        stem = "bench_build_np" + ("_concurrent" if a.concurrent else "")
        (a.out / f"{stem}.txt").write_text(text + "\n")
        (a.out / f"{stem}.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=float) + "\n")
        print(f"wrote {a.out / (stem + '.json')}, {a.out / (stem + '.txt')}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())

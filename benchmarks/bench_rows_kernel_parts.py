"""What one MPC-DF step with QP rows costs in its parts that are (or will be) C: a lower bound of the kernel.

On a closed loop of the given scenario (default: the quarter car's ``highway_bump``) with the Python
step (the reference), it records every QP the step solves and the inputs of every generated call,
then times, each over the recorded sequence (best of ``--repeat`` passes, per call):

* the generated CasADi Functions of the step (:mod:`flatmpc.controllers.mpc_df.prediction`,
  ``rows``, ``hot_path``): the plan's feedback Jacobians (``hold_plan``), the per-stage hold
  exponential (``hold_exp``, only on the steps that re-discretize), the plant's sample along the plan
  (``sample``), the input map's linearization (``alpha``) and the step function, each one
  FastFunction call (its Python call overhead of ~0.5-1 us included);
* the soft-row QP in C (:class:`flatmpc.cgen.rows_qp.CompiledSoftQP`, the recorded sequence
  replayed with its own working set; ctypes and the copies included) against the Python backend's
  solve time recorded in the loop;
* steps 7-8 in C (:class:`flatmpc.cgen.force_qp.CompiledForceQP`: the actuator rows along the
  plan, the QP, the re-linearization loop) replayed from the recorded inputs, per step, against
  the Python step's own ``_force_rows`` + ``_solve_qp`` + ``_relinearize`` time in the loop;
* the whole Python step (the controller's own step time).

    python benchmarks/bench_rows_kernel_parts.py [--model quarter_car] [--scenario highway_bump] [--repeat 5]

Prints a table and the machine with its load (the numbers scatter with the load of a shared machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from flatmpc.bench import machine_info
from flatmpc.cgen.force_qp import CompiledForceQP
from flatmpc.cgen.rows_qp import CompiledSoftQP
from flatmpc.experiment import Experiment

_ns = time.perf_counter_ns


class _Recorder:
    """Wraps a FastFunction: the inputs of every call recorded (copies), the call itself unchanged."""

    def __init__(self, ff) -> None:
        self.ff, self.calls = ff, []
        self.arg, self.res = ff.arg, ff.res

    def __call__(self) -> None:
        self.calls.append({k: np.array(v, copy=True) for k, v in self.ff.arg.items()})
        self.ff()

    def __getattr__(self, name: str):
        return getattr(self.ff, name)


def _time_calls(rec: _Recorder, repeat: int) -> tuple[float, int]:
    """Median over the recorded calls of the best of ``repeat`` passes [us], and the calls per run."""
    ff, calls = rec.ff, rec.calls
    if not calls:
        return float("nan"), 0
    best = np.full(len(calls), np.inf)
    for _ in range(repeat):
        for i, a in enumerate(calls):
            for k, v in a.items():
                ff.arg[k][...] = v
            t0 = _ns()
            ff()
            best[i] = min(best[i], _ns() - t0)
    return float(np.median(best)) / 1e3, len(calls)


def _record_rows(c) -> tuple[list[dict], dict[int, int]]:  # an MPCDFController with actuator rows
    """The inputs of every rows + first solve (and its re-linearization budget) of the Python step, and
    the Python time of that work per step [ns] (recorded during the loop)."""
    units: list[dict] = []
    t_py: dict[int, int] = {}
    state = {"inside": False}
    force, solve, relin = c._force_rows, c._solve_qp, c._relinearize

    def timed(fn):
        def call(*a, **k):
            t0 = _ns()
            out = fn(*a, **k)
            t_py[c.state.k] = t_py.get(c.state.k, 0) + _ns() - t0
            return out
        return call

    def force_rows(S, Dr, x, dbar, z, V=None, pred=None):
        out = force(S, Dr, x, dbar, z, V, pred)
        if not state["inside"]:
            Np, nx, nb = c.Np, c.nx, c.n_dbar
            W3, free = ((c.hess.W.reshape(Np, nx, c.NU), np.matmul(c.terms.Phi3, z) @ S.T) if c.linear
                        else pred if pred is not None else c._prediction(S, z))
            D = ((np.vstack([dbar, c.ws.dpred.reshape(Np, nb)[:-1]]) if c.preview_model else np.tile(dbar, (Np, 1)))
                 if nb else np.zeros((Np, 0)))
            off = 0.0 if pred is not None else c._offsets(S, Dr, x, dbar, z, for_cost=False)
            units.append({"step": c.state.k, "first": (x.copy(), free + off, W3.copy(), D, c.rows.Vlin.copy()),
                          "n_more": 0})
        return out

    def solve_qp(rows, H=None):
        if not state["inside"]:
            nr = c.n_state_rows
            Hq = H if H is not None else (c.Hs if c.state.H_pending else None)
            r = c.rows
            units[-1].update(gs=c.ws.gs.copy(), lo=r.l[:nr].copy(), hi=r.u[:nr].copy(), As=r.A[:nr].copy(),
                             H=None if Hq is None else np.array(Hq, copy=True),
                             pen=c._soft_weights() if (not c.linear and c.rows.layout.soft_mask.any()) else None)
        return solve(rows, H)

    def relinearize(*a):
        state["inside"] = True
        try:
            return relin(*a)
        finally:
            state["inside"] = False
            units[-1]["n_more"] = 0 if c.rows.layout.exact else c.options.relinearize_iter - 1

    c._force_rows, c._solve_qp, c._relinearize = timed(force_rows), timed(solve_qp), timed(relinearize)
    return units, t_py


def _time_rows(c, units: list[dict], repeat: int) -> np.ndarray:
    """Per step, the best of ``repeat`` replays of its units through CompiledForceQP [ns]."""
    rl = c.rows.layout
    s = c.options.qp_settings()
    q, h = c._soft_weights() if rl.soft_mask.any() else (np.zeros(0), np.zeros(0))
    per: dict[int, float] = {}
    for _ in range(repeat):
        k = CompiledForceQP(c.rows.alpha.function, c.nx, c.nu, c.n_dbar, c.Np, rl.n_limit_stages, rl.soft_mask, q, h,
                            c._qp_problem0, c.u_min, c.u_max, c.Dv, rl.force_scale, c.p,
                            c.options.relinearize_tol, s.eps_abs, s.max_iter)
        this: dict[int, int] = {}
        for un in units:
            if un["pen"] is not None:
                k.penalty(*un["pen"])
            t0 = _ns()
            flag = k.first(*un["first"], un["gs"], un["lo"], un["hi"], H=un["H"], Astate=un["As"])
            if un["n_more"]:
                k.relinearize(flag, un["n_more"])
            this[un["step"]] = this.get(un["step"], 0) + _ns() - t0
        for st, t in this.items():
            per[st] = min(per.get(st, np.inf), t)
    return np.array([per[st] for st in sorted(per)], dtype=float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="quarter_car")
    ap.add_argument("--scenario", default="highway_bump")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    exp = Experiment.from_model(a.model, scenario=a.scenario)
    c = exp.make_controller("mpc-df", engine="python")
    recs = {}
    for name, owner, attr in (("hold_plan", c.pred, "hold_plan"), ("sample", c.pred, "sample"),
                              ("alpha", c.rows, "alpha")):
        ff = getattr(owner, attr, None)
        if ff is not None:
            recs[name] = _Recorder(ff)
            setattr(owner, attr, recs[name])
    if c._sf is not None:  # the step function: its frozen record with the recorder in place of the call
        recs["step function"] = _Recorder(c._sf.ff)
        c._sf = dataclasses.replace(c._sf, ff=recs["step function"])
    if c.pred.rediscretizes:
        recs["hold_exp (per re-discretization)"] = _Recorder(c.pred.hold_exp._ff)
        c.pred.hold_exp._ff = recs["hold_exp (per re-discretization)"]
    qps, t_py = [], []

    def record(qp) -> None:
        solve = qp.solve

        def recorded(g=None, *, x0=None, A=None, l=None, u=None, H=None):
            qps.append(tuple(None if v is None else np.array(v, copy=True) for v in (g, H, A, l, u)))
            t0 = _ns()
            res = solve(g, x0=x0, A=A, l=l, u=u, H=H)
            t_py.append(_ns() - t0)
            return res

        qp.solve = recorded

    record(c.qp)
    make = c._make_qp

    def make_recorded() -> None:  # reset() builds a fresh backend: recorded too
        make()
        record(c.qp)

    c._make_qp = make_recorded
    units, t_rows_py = _record_rows(c) if c.force_limits else ([], {})
    r = exp.run(c)
    steps = len(r.t) - 1
    print(f"{a.model} / {a.scenario}: {steps} steps, Np = {c.Np}, NU = {c.NU}, rows {c.rows.A.shape[0]} "
          f"({int(c.rows.layout.soft_mask.sum())} soft), QP solves {len(qps)}, re-discretizations {c.n_hold_updates}")
    st = np.asarray(r.step_time, dtype=float) * 1e6
    print(f"{'whole Python step (recording hooks on)':40s} median {np.median(st):8.1f} us   "
          f"p99 {np.percentile(st, 99):8.1f} us")
    for name, rec in recs.items():
        t, n = _time_calls(rec, a.repeat)
        print(f"{name:40s} median {t:8.2f} us   {n / steps:5.2f} calls per step")
    p, s = c._qp_problem0, c.options.qp_settings()
    w = c._soft_weights() if c.rows.layout.soft_mask.any() else (np.zeros(0), np.zeros(0))
    best, again = np.full(len(qps), np.inf), np.full(len(qps), np.inf)
    for _ in range(a.repeat):
        cq = CompiledSoftQP(p.n, p.m, c.rows.layout.soft_mask, p.lb, p.ub, *w, p.H, p.g, p.A, p.l, p.u, s.eps_abs,
                            s.max_iter)
        for i, (g, H, A, lo, hi) in enumerate(qps):
            t0 = _ns()
            cq.solve(g, H=H, A=A, l=lo, u=hi)
            t1 = _ns()
            cq.solve(g)  # the same QP again from its own optimum: the binding's floor and DAQP's optimality check
            best[i] = min(best[i], t1 - t0)
            again[i] = min(again[i], _ns() - t1)
    print(f"{'QP in C (CompiledSoftQP, ctypes incl.)':40s} median {np.median(best) / 1e3:8.2f} us   "
          f"p99 {np.percentile(best, 99) / 1e3:8.2f} us   {len(qps) / steps:5.2f} solves per step")
    print(f"{'  the same QP re-solved at its optimum':40s} median {np.median(again) / 1e3:8.2f} us")
    tp = np.asarray(t_py, dtype=float)
    print(f"{'QP through the Python backend':40s} median {np.median(tp) / 1e3:8.2f} us   "
          f"p99 {np.percentile(tp, 99) / 1e3:8.2f} us")
    if units:
        tc = _time_rows(c, units, a.repeat) / 1e3
        tpy = np.array([t_rows_py[k] for k in sorted(t_rows_py)], dtype=float) / 1e3
        print(f"{'steps 7-8 in C (rows + QP + re-lin.)':40s} median {np.median(tc):8.2f} us   "
              f"p99 {np.percentile(tc, 99):8.2f} us   per step with rows ({tc.size})")
        print(f"{'steps 7-8 in the Python step':40s} median {np.median(tpy):8.2f} us   "
              f"p99 {np.percentile(tpy, 99):8.2f} us")
    m = machine_info()
    print(f"machine: {m.cpu_model}, {m.usable_cpus} usable CPUs, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

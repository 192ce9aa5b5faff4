"""Steps 7-8 of MPC-DF's step in C (flatmpc.cgen.force_qp.CompiledForceQP) against the Python step.

Along whole closed loops of the Python step, every "actuator rows along a plan + QP solve" of the
controller (``rows._force_rows`` then ``apply._solve_qp``) and every re-linearization loop
(``rows._relinearize``) is repeated in C from the same inputs (the stage start, the prediction's
free part and sensitivity, the disturbance, the plan it linearizes along, gs, the state rows), with
the C QP's own working set; the C solution must equal the Python one to 1e-9 relative after the
first solve and after the loop, with the same number of solves. A second C twin re-solves where the
loop skips a re-solve (no actuator row active, the re-linearized rows hold at the solution): its
solution must equal the kept one to 1e-9 (on highway_bump most loops skip). Systems: the quarter car's
highway_bump (linear state map, soft travel rows), the half car (MIMO, linear map, Np = 10), and
our own tests/natural_models with nonlinear state maps and binding input limits (the tanh motor
with its soft speed limit, the CSTR, the maglev from 1 mA), where the plan linearization calls the
rows along its own plan and the state rows move with the linearization.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.cgen.force_qp import CompiledForceQP
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

MODELS = Path(__file__).with_name("natural_models")

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / (1 + max |b|) over the finite entries of b; inf where the infinite entries differ."""
    fin = np.isfinite(b)
    if not np.array_equal(a[~fin], b[~fin]):
        return float("inf")
    return float(np.max(np.abs(a[fin] - b[fin]), initial=0.0) / (1.0 + np.max(np.abs(b[fin]), initial=0.0)))


class _Twin:
    """Runs CompiledForceQP beside the controller's Python rows, QP and re-linearization (module docstring)."""

    def __init__(self, c) -> None:  # an MPCDFController with actuator rows
        self.c = c
        self.k: CompiledForceQP | None = None
        self.k_full: CompiledForceQP | None = None  # re-solves where the loop skips (exact_skip off)
        self.full_worst, self.skipped = 0.0, 0
        self.inside = False
        self.worst, self.rows_worst, self.units, self.loops, self.extra_py, self.flag = 0.0, 0.0, 0, 0, 0, 1
        self._wrap()

    def _build(self) -> CompiledForceQP:
        c, s = self.c, self.c.options.qp_settings()
        rl = c.rows.layout
        q, h = c._soft_weights() if rl.soft_mask.any() else (np.zeros(0), np.zeros(0))
        return CompiledForceQP(c.rows.alpha.function, c.nx, c.nu, c.n_dbar, c.Np, rl.n_limit_stages, rl.soft_mask,
                               q, h,
                               c._qp_problem0, c.u_min, c.u_max, c.Dv, rl.force_scale, c.p,
                               c.options.relinearize_tol, s.eps_abs, s.max_iter)

    def _wrap(self) -> None:
        c = self.c
        make, force, solve, relin = c._make_qp, c._force_rows, c._solve_qp, c._relinearize

        def make_twin() -> None:  # reset(): a fresh backend, a fresh C twin
            make()
            self.k = self.k_full = None

        def force_rows(S, Dr, x, dbar, z, V=None, pred=None, D_start=None):
            out = force(S, Dr, x, dbar, z, V, pred, D_start)
            if not self.inside:
                Np, nx, nb = c.Np, c.nx, c.n_dbar
                if pred is not None:  # the prediction along the plan (.iterated): all of x_i
                    W3, free = pred
                elif c.linear:
                    W3, free = c.hess.W.reshape(Np, nx, c.NU), np.matmul(c.terms.Phi3, z) @ S.T
                else:
                    W3, free = c._prediction(S, z)
                if D_start is not None:  # the samples' dbar at the stage starts (.plan_sample, no preview)
                    D = np.array(D_start, copy=True)
                elif nb:
                    D = (np.vstack([dbar, c.ws.dpred.reshape(Np, nb)[:-1]]) if c.preview_model
                         else np.tile(dbar, (Np, 1)))
                else:
                    D = np.zeros((Np, 0))
                off = 0.0 if pred is not None else c._offsets(S, Dr, x, dbar, z, for_cost=False)
                self.inputs = (x.copy(), free + off, W3.copy(), D, c.rows.Vlin.copy())
            return out

        def solve_qp(rows, H=None):
            if self.inside:
                self.extra_py += 1
                return solve(rows, H)
            nr = c.n_state_rows
            Hq = H if H is not None else (c.Hs if c.state.H_pending else None)
            Hq = None if Hq is None else np.array(Hq, copy=True)
            gs, lo, hi, As = c.ws.gs.copy(), c.rows.l[:nr].copy(), c.rows.u[:nr].copy(), c.rows.A[:nr].copy()
            res = solve(rows, H)
            if self.k is None:
                self.k, self.k_full = self._build(), self._build()
                self.k_full.exact_skip(False)
            if not c.linear and c.rows.layout.soft_mask.any():
                self.k.penalty(*c._soft_weights())
                self.k_full.penalty(*c._soft_weights())
            self.flag = self.k.first(*self.inputs, gs, lo, hi, H=Hq, Astate=As)
            self.flag_full = self.k_full.first(*self.inputs, gs, lo, hi, H=Hq, Astate=As)
            A, lo_c, hi_c = self.k.rows()
            self.rows_worst = max(self.rows_worst, _rel(A, c.rows.A), _rel(lo_c, c.rows.l), _rel(hi_c, c.rows.u))
            assert (self.flag in (1, 2)) == res.ok, (self.flag, res.status)
            if res.ok:
                self.worst = max(self.worst, _rel(self.k.x, res.x))
            self.units += 1
            return res

        def relinearize(res, rows, S, Dr, x, dbar, z):
            self.inside, self.extra_py = True, 0
            try:
                out = relin(res, rows, S, Dr, x, dbar, z)
            finally:
                self.inside = False
            n_more = 0 if c.rows.layout.exact else c.options.relinearize_iter - 1
            flag, n = self.k.relinearize(self.flag, n_more)
            assert n == self.extra_py, (n, self.extra_py)
            assert (flag in (1, 2)) == out.ok, (flag, out.status)
            if out.ok:
                self.worst = max(self.worst, _rel(self.k.x, out.x))
            # the same loop re-solving where it skipped: the same point, at least as many solves
            flag_f, n_f = self.k_full.relinearize(self.flag_full, n_more)
            assert n_f >= n and (flag_f in (1, 2)) == out.ok, (n_f, n, flag_f)
            if out.ok:
                self.full_worst = max(self.full_worst, _rel(self.k_full.x, out.x))
            self.skipped += n_f > n
            self.loops += 1
            return out

        c._make_qp, c._force_rows, c._solve_qp, c._relinearize = make_twin, force_rows, solve_qp, relinearize


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    pytest.param("half_car", None, {"Np": 10}, marks=pytest.mark.slow),
    pytest.param(str(MODELS / "tanh_motor.py"), "speed_limit", {}, marks=pytest.mark.slow),
    (str(MODELS / "cstr.py"), None, {}),
    pytest.param(str(MODELS / "maglev.py"), "coil_start", {}, marks=pytest.mark.slow),
])
def test_c_rows_and_qp_equal_the_python_step(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    c = exp.make_controller("mpc-df", engine="python", **opts)
    assert c.force_limits
    twin = _Twin(c)
    exp.run(c)
    assert twin.units >= 100, twin.units
    assert twin.rows_worst <= 1e-9, twin.rows_worst  # the rows themselves (A, l, u), state rows included
    assert twin.worst <= 1e-9, twin.worst
    assert twin.full_worst <= 1e-9, twin.full_worst  # a skipped re-solve returns the point the loop kept
    if c.linear:  # the re-linearization loop ran at every step, skipping re-solves on many
        assert twin.loops >= 100 and twin.skipped >= 20, (twin.loops, twin.skipped)

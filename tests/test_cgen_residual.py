"""Step 5 of MPC-DF's step in C (flatmpc.cgen.residual.CompiledResidual) against the Python step.

Along closed loops of the Python step (``hold_update_along="plan"`` on a linear state map: the
residual runs every step), every ``RunningPrediction.apply_residual`` is repeated in C from the same stage
starts, inputs, plan, disturbance and stage hold; the propagated residual Zr and its gradient must
equal the Python step's to 1e-9 relative, and a non-finite disturbance gives no residual in both.
Systems: the quarter car's highway_bump (the Hermite
polynomial of d and its previewed derivatives) and the half car (MIMO, two road inputs) with the
re-discretization along the plan.
"""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.cgen.residual import CompiledResidual
from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


@needs_cc
@pytest.mark.parametrize(("model", "scenario", "opts"), [
    ("quarter_car", "highway_bump", {}),
    pytest.param("half_car", None, {"Np": 10, "hold_update_along": "plan"}, marks=pytest.mark.slow),
])
def test_c_residual_equals_the_python_step(model: str, scenario: str | None, opts: dict) -> None:
    exp = Experiment.from_model(model, **({"scenario": scenario} if scenario else {}))
    c = exp.make_controller("mpc-df", engine="python", **opts)
    assert c.pred.residual
    W1, W2 = c.pred.W12
    k = CompiledResidual(c.pred.sample.function, c.nx, c.nu, c.n_dbar, c.system.nd, c.Np,
                         c.pred.d_orders if c.pred.hermite else 0, c.options.Ts, c.M, c.N.reshape(c.nx, c.n_dbar),
                         c.z_offset, W1, W2, c.p)
    worst, calls = [0.0], [0]
    orig = c.pred.apply_residual

    def apply_residual(X, U, Vp, Dall):
        orig(X, U, Vp, Dall)
        Np = c.Np
        h = c.pred.stage_hold if c.pred.stage_hold is not None else c.pred.hold
        Ad = h.Ad if h.Ad.ndim == 3 else np.broadcast_to(h.Ad, (Np, *h.Ad.shape))
        Bd = h.Bd if h.Bd.ndim == 3 else np.broadcast_to(h.Bd, (Np, *h.Bd.shape))
        E = h.E if h.E.ndim == 4 else np.broadcast_to(h.E, (Np, *h.E.shape))
        ok = k.eval(X, U, Vp, Dall, Ad, Bd, E[:, 0], E[:, 1], c.pred.Gr)
        assert ok == (c.pred.Zr is not None)
        if ok:
            worst[0] = max(worst[0], _rel(k.Zr, c.pred.Zr), _rel(k.g, c.pred.g_res))
        if calls[0] == 50:  # a non-finite dbar at the horizon's end: no residual, in C as in Python
            bad = np.array(Dall, copy=True)
            bad[-1, 0] = np.nan
            Zr0, g0 = k.Zr.copy(), k.g.copy()
            assert not k.eval(X, U, Vp, bad, Ad, Bd, E[:, 0], E[:, 1], c.pred.Gr)
            assert np.array_equal(k.Zr, Zr0) and np.array_equal(k.g, g0)
            orig(X, U, Vp, bad)
            assert c.pred.Zr is None
            orig(X, U, Vp, Dall)  # the step's own residual again
        calls[0] += 1

    c.pred.apply_residual = apply_residual
    exp.run(c)
    assert calls[0] >= 100 and c.n_hold_updates > 0, (calls[0], c.n_hold_updates)
    assert worst[0] <= 1e-9, worst[0]

"""The C re-discretization and re-condensing of the step with rows (flatmpc/cgen/condense.py) against the
Python step's own: ``HoldExponential.discretize`` and scipy's expm (``discretize_feedback``) for the
stage hold, ``_condense`` and ``_build_state_rows(rescale=False)`` for the prediction, ``drift_prediction``
for the drift; on the quarter car's highway_bump (weighted quantities with their disturbance terms, soft
travel rows, the previewed drift), the half car (MIMO) and our own stroke actuator
(tests/natural_models/stroke_actuator.py: a quantity with an offset q0, a stroke-dependent feedback).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent

needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled

CASES = {
    "quarter_car": ("quarter_car", {"scenario": "highway_bump"}, {}),
    "stroke_actuator": (str(HERE / "natural_models" / "stroke_actuator.py"), {}, {}),
    "half_car": ("half_car", {}, {"Np": 12, "hold_update_along": "plan"}),
}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference relative to the reference's largest entry."""
    b = np.asarray(b, dtype=float)
    return float(np.max(np.abs(np.asarray(a).reshape(b.shape) - b)) / max(float(np.max(np.abs(b))), 1e-300))


def _setup(case: str) -> tuple[object, object]:
    from flatmpc.cgen.condense import CompiledCondense
    from flatmpc.controllers.mpc_df.c_engine_rows import condense_constants

    model, load, opts = CASES[case]
    c = Experiment.from_model(model, **load).make_controller("mpc-df", engine="python", **opts)
    return c, CompiledCondense(**condense_constants(c))


def _feedback(c: object, spread: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-stage K around the constructed one (relative spread) and a Kd of the constructed one's scale."""
    rng = np.random.default_rng(seed)
    K0 = c.pred.hold0.K
    K = K0[None] * (1.0 + spread * rng.standard_normal((c.Np, *K0.shape)))
    Kd = (1.0 + np.abs(c.pred.hold0.Kd)) * rng.standard_normal((c.Np, c.nu, c.n_dbar))
    return K, Kd


PARAMS = ["quarter_car", pytest.param("stroke_actuator", marks=pytest.mark.slow),
          pytest.param("half_car", marks=pytest.mark.slow)]
"""The half car's controller takes ~10 s to build, the stroke actuator's first condensing compile about as long."""


@needs_cc
@pytest.mark.parametrize("case", PARAMS)
def test_the_stage_hold_equals_the_python_exponential_and_scipy(case: str) -> None:
    """Near the constructed feedback and 30x away from it (where the C doubles several times more and the
    Python step's generated squarings no longer cover the norm): both equal to 1e-12 of each array's largest
    entry, and to scipy's expm."""
    from flatmpc.controllers.mpc_df.hold import discretize_feedback

    c, k = _setup(case)
    most = 0
    for spread, seed in ((0.3, 0), (30.0, 1)):
        K, Kd = _feedback(c, spread, seed)
        ok, h, s = k.hold(K, Kd)
        most = max(most, s)
        ref = c.pred.hold_exp.discretize(K, Kd)
        exact = discretize_feedback(c.maps, c.options.Ts, K, Kd)
        assert ok
        for r in (ref, exact):
            assert _rel(h["Ad"], r.Ad) <= 1e-12 and _rel(h["Bd"], r.Bd) <= 1e-12
            assert _rel(h["E1"], r.E[:, 0]) <= 1e-12 and _rel(h["E2"], r.E[:, 1]) <= 1e-12
    assert most >= 3


@needs_cc
def test_a_non_finite_feedback_is_refused() -> None:
    c, k = _setup("quarter_car")
    K, Kd = _feedback(c, 0.1, 2)
    K[3, 0, 1] = np.nan
    ok, _, _ = k.hold(K, Kd)
    assert not ok


@needs_cc
@pytest.mark.parametrize("case", PARAMS)
def test_the_condensed_prediction_equals_the_python_condensing(case: str) -> None:
    """Every array the C step reads after a re-condensing, against ``_condense`` + ``_build_state_rows`` on the
    same stage hold: 1e-12 relative to each array's largest entry (measured <= 1e-15)."""
    c, k = _setup(case)
    K, Kd = _feedback(c, 0.3, 3)
    hold = c.pred.hold_exp.discretize(K, Kd)
    c.pred.stage_hold = hold
    c.pred.condense()
    c._use_running_terms()
    if c.n_state_rows:
        c.rows.build_state_rows(c.hess.W, c.terms.Phi3, rescale=False)
    h = {"Ad": hold.Ad, "Bd": hold.Bd, "E1": hold.E[:, 0], "E2": hold.E[:, 1]}
    out = k.run(h)
    nr = c.n_state_rows
    ref = {"Phi": c.Phi, "Psi": c.Psi, "W3": c.hess.W, "Hs": c.Hs, "Fs": c.Fs, "Gs": c.Gs, "Gds": c.Gds,
           "Gr": c.pred.Gr}
    if nr:
        ref.update(Kz=c.rows.Kz, Astate=c.rows.A[:nr])
    assert bool(out["drift"]) == (c.terms.Pd is not None)
    for name, v in ref.items():
        assert _rel(out[name], v) <= 1e-12, (name, _rel(out[name], v))
    assert np.max(np.abs(out["g0s"] - c.g0s)) <= 1e-12 * (1.0 + np.max(np.abs(c.g0s)))
    if case == "stroke_actuator":  # the quantity with an offset: a constant gradient
        assert np.max(np.abs(c.g0s)) > 0
    rng = np.random.default_rng(4)
    Dall = rng.standard_normal((c.Np + 1, c.n_dbar))
    assert _rel(k.drift(h, Dall), (c.terms.Pd @ Dall.reshape(-1)).reshape(c.Np, c.nx)) <= 1e-12


@needs_cc
@pytest.mark.parametrize("case", PARAMS)
def test_the_kernels_path_through_the_holds_factors_equals_the_plain_one(case: str) -> None:
    """After ``hold``, ``run(held=True)`` (the drift's terms through E = T Kd, what the step calls) equals
    ``run`` on the hold's own E to 1e-13 of each array's largest entry."""
    c, k = _setup(case)
    K, Kd = _feedback(c, 0.3, 5)
    ok, h, _ = k.hold(K, Kd)
    assert ok
    held, plain = k.run(h, held=True), k.run(h)
    for name in ("Hs", "Fs", "Gs", "Gds", "g0s", "Gr"):
        assert _rel(held[name], plain[name]) <= 1e-13, (name, _rel(held[name], plain[name]))

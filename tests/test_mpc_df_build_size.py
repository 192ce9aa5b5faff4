"""MPC-DF's per-step function: generated C size independent of Np, results unchanged.

The step function of a linear state map is built with MX symbols beyond
``hot_path.SX_MAX_PRODUCT_TERMS`` product terms, so the matrix products are ``casadi_mtimes``
loops in the C instead of NU^2 expanded scalar operations. Everything here runs in buffer mode
(source generated, nothing compiled).

The reference closed loops were recorded with the previous code (SX symbols at every Np, commit
49b2702) in buffer mode: quarter car, default scenario (Np = 5) over 1 s, and highway_bump
(preview, DAQP, limits binding) at Np = 20 over its 1 s. Tolerance 1e-10 relative: the products'
summation order may differ between SX and ``casadi_mtimes`` (measured: identical to the last bit).
"""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.compiled.codegen import generate_source
from flatmpc.controllers.mpc_df import hot_path
from flatmpc.experiment import Experiment

RTOL = 1e-10
K_SAMPLES = [0, 33, 66, 99, 132, 165, 199]
# recorded with commit 49b2702 (SX step function), fast_mode="buffer"
REFERENCE = {
    "default": {
        "u_rms": 57.98868207100673,
        "x_end": [0.00026620702268533735, -0.001672612109413399, -0.0020000000104676034, 0.01256637060335333],
        "u_samples": [-81.71117316508915, 9.746124371474274, -54.98344819771297, -10.642825694074432,
                      109.7955442196233, -29.081817961111835, 8.943297469515175],
        "x_rms": [0.00026261949521581347, 0.004491775604645082, 0.001973057915809831, 0.03374670101461786],
    },
    "highway_bump": {
        "u_rms": 1216.4128615497832,
        "x_end": [0.054448844586970184, -0.05673425357137928, 0.0001230676705271464, -0.00033035029419181607],
        "u_samples": [0.0, 1022.6333220901453, 1146.8689685842155, 1415.0837777353288, 1390.8739224391386,
                      1281.1785784348556, 1091.653044439618],
        "x_rms": [0.05339790390274307, 0.19527851268780794, 0.022298827640399838, 0.6887828830530803],
    },
}


def _experiment(scenario: str, duration: float | None = None) -> Experiment:
    kw = {} if scenario == "default" else {"scenario": scenario}
    return Experiment.from_model("quarter_car", duration=duration, **kw)


def _source_bytes(ctrl) -> int:
    return len(generate_source(ctrl._step_ff.function).encode())


@pytest.mark.parametrize("scenario", ["default", "highway_bump"])
def test_generated_source_does_not_grow_with_the_horizon(scenario) -> None:
    exp = _experiment(scenario)
    sizes = {}
    big = 400 if scenario == "default" else 200  # highway_bump's rows make Np = 400 slow to construct (27 s)
    for Np in (20, big):
        ctrl = exp.make_controller("mpc-df", Np=Np, fast_mode="buffer")
        assert ctrl._step_ff is not None and ctrl._fused and ctrl.NU == Np
        assert ctrl._step_ff.function.is_a("MXFunction"), Np
        sizes[Np] = _source_bytes(ctrl)
    # quadratic growth (the SX build) would be 400x here; 0.8 MB at Np = 100 before (default scenario)
    assert sizes[big] < 2 * sizes[20], sizes
    assert sizes[big] < 100_000, sizes


def test_the_rule_picks_sx_for_small_products_only() -> None:
    lim = hot_path.SX_MAX_PRODUCT_TERMS
    assert hot_path.step_symbols(5, 4, 0, 5) == "SX"  # the paper's Np = 5: 61 terms
    assert hot_path.product_terms(5, 4, 0, 5) == 16 + 20 + 25 <= lim
    assert hot_path.step_symbols(20, 4, 0, 20) == "MX"
    assert hot_path.step_symbols(5, 4, 3, 5) == "SX" and hot_path.step_symbols(10, 4, 3, 10) == "MX"
    exp = _experiment("default")
    assert exp.make_controller("mpc-df", fast_mode="buffer")._step_ff.function.is_a("SXFunction")


@pytest.mark.parametrize("scenario", ["default", "highway_bump"])
def test_closed_loop_equals_the_previous_code(scenario) -> None:
    exp = _experiment(scenario, duration=1.0)
    # the golden values were recorded with the v-held prediction; this test guards the build (SX/MX), not the
    # model: highway_bump's zoh would choose the u-held one (tests/test_prediction_hold.py tests that)
    ctrl = exp.make_controller("mpc-df", fast_mode="buffer",
                               **({} if scenario == "default" else {"Np": 20, "prediction_hold": "v",
                                                                     "soft_penalty": (1e4, 1e6)}))
    assert ctrl._fused
    r = exp.run(ctrl)
    ref = REFERENCE[scenario]
    assert r.u.shape == (200, 1)
    np.testing.assert_allclose(np.sqrt(np.mean(r.u**2)), ref["u_rms"], rtol=RTOL)
    np.testing.assert_allclose(r.u[K_SAMPLES, 0], ref["u_samples"], rtol=RTOL, atol=1e-300)
    np.testing.assert_allclose(r.x[-1], ref["x_end"], rtol=RTOL)
    np.testing.assert_allclose(np.sqrt(np.mean(r.x**2, axis=0)), ref["x_rms"], rtol=RTOL)


@pytest.mark.parametrize(("scenario", "Np"), [("default", 5), ("default", 30), ("highway_bump", 5),
                                              ("highway_bump", 20)])
def test_mx_and_sx_builds_agree(scenario, Np, monkeypatch) -> None:
    """The same graph with either symbol kind: every output equal to 1e-12 relative."""
    exp = _experiment(scenario, duration=0.1)
    outs = {}
    for kind, lim in (("SX", 10**12), ("MX", -1)):
        monkeypatch.setattr(hot_path, "SX_MAX_PRODUCT_TERMS", lim)
        ctrl = exp.make_controller("mpc-df", Np=Np, fast_mode="buffer")
        ff = ctrl._step_ff
        assert ff.function.is_a(f"{kind}Function")
        rs = np.random.default_rng(Np)
        for name in ("x", "dbar", "preview", "v_qp"):
            if name in ff.arg:
                ff.arg[name][:] = rs.standard_normal(ff.arg[name].shape) * 0.01
        ff()
        outs[kind] = {k: v.copy() for k, v in ff.res.items()}
    assert set(outs["SX"]) == set(outs["MX"]) >= {"z", "gs", "V", "viol", "chk", "u", "u_qp"}
    for k, v in outs["SX"].items():
        if k == "viol" and not np.isfinite(v[0]):  # -inf: no finite bound on v (highway_bump: rows only)
            assert outs["MX"][k][0] == v[0]
            continue
        assert np.all(np.isfinite(v)), k
        np.testing.assert_allclose(outs["MX"][k], v, rtol=1e-12, atol=1e-12 * max(1.0, np.max(np.abs(v))), err_msg=k)

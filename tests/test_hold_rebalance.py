"""The u-held chain's exponential where the plan's feedback moves decades away from the constructed one.

A servo-valve cylinder (tests/test_trial6_nonlinear_step_size.py's ``_cylinder``: position, velocity and
chamber pressure, the pressure in Pa) has a linear state map with an offset (the weight m g), so MPC-DF runs
its linear path (``state_map_path="linear"``, the default's choice, stated) and re-discretizes the hold along
the plan. The constructed feedback (dv/dz, K = (-4.9e-24,
-1.75e4, -5): the position gain 0 up to the input map's rounding) is balanced with powers of two about 1e10
apart; along the plan its position gain reaches 1e4 and its pressure gain 90 (the valve near its closed
position), and with the constructed balancing the generator's balanced norm reaches 1e13 while the
exponential is within 2 of the identity: the squarings then amplified the rounding to overflow, the Python
step refused 108 of 109 re-discretizations (keeping a stale prediction, two fallbacks) while the C step took
them all. Both now re-balance at the plan's K where that lowers the norm. Checked: the re-balanced
exponential against scipy's, the numpy balancing against scipy's, the C condensing's hold against scipy's at
the same K, the closed loop (no fallback, the hold re-discretized), the C step against the Python step,
and that the nonlinear path (whose C step evaluates the generated exponential, not a re-balancing) keeps the
constructed balancing.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from flatmpc.compiled.codegen import find_compiler
from flatmpc.controllers.mpc_df.hold import discretize_feedback, hold_generator
from flatmpc.controllers.mpc_df.hold_expm import HoldExponential, balance_powers_of_two
from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel

HERE = Path(__file__).parent
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(scope="module")
def cylinder() -> Experiment:
    import test_trial6_nonlinear_step_size as mod

    system, scenario = mod._cylinder()
    scenario = dataclasses.replace(scenario, duration=0.3)
    loaded = LoadedModel(system.name, Path(mod.__file__), system, scenario, sys.modules[mod.__name__])
    return Experiment.from_model(loaded)


def _moved_feedback(c) -> tuple[np.ndarray, np.ndarray]:
    """A plan's K of the cylinder's closed loop (the constructed one is (0, -1.75e4, -5))."""
    K0 = np.asarray(c.pred.hold0.K, dtype=float).reshape(c.nu, c.nx)
    K = np.broadcast_to(K0, (c.Np, c.nu, c.nx)).copy()
    K[:, 0, 0] = np.linspace(-8.3e3, -2.3e4, c.Np)  # the valve's position gain near its closed position
    K[:, 0, 1] = -1.79e4
    K[:, 0, 2] = np.linspace(-79.0, -91.0, c.Np)
    return K, np.zeros((c.Np, c.nu, c.n_dbar))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_the_moved_feedback_is_re_balanced_and_matches_scipy(cylinder: Experiment) -> None:
    c = cylinder.make_controller("mpc-df", engine="python", state_map_path="linear")
    assert c.linear and c.maps.state_map_kind == "linear"
    K, Kd = _moved_feedback(c)
    # the constructed feedback as the closed loop has it: its position gain is 0 up to the input map's rounding,
    # -4.9e-24, and balancing scales that tiny entry up by 2^35 (exactly 0, it would leave it alone)
    K0 = np.array([[-4.9e-24, -1.75e4, -5.0]])
    np.testing.assert_allclose(np.asarray(c.pred.hold0.K, dtype=float).reshape(K0.shape), K0, rtol=1e-6, atol=1e-6)
    he = HoldExponential(c.maps, c.options.Ts, K0, c.Np, mode="buffer")
    assert float(np.max(he.norms(K))) > 1e9 * he.limit  # the constructed balancing is far off at this K
    h = he.discretize(K, Kd)
    ref = discretize_feedback(c.maps, c.options.Ts, K, Kd)
    assert he.n_rebalanced == 1
    assert _rel(h.Ad, ref.Ad) < 1e-11 and _rel(h.Bd, ref.Bd) < 1e-11
    G = np.broadcast_to(hold_generator(c.maps.A, c.maps.B, c.options.Ts), (c.Np, he.n, he.n)).copy()
    G[:, : he.nz, : he.nz] = c.maps.A + c.maps.B @ K
    assert _rel(he.exponentials(K), scipy.linalg.expm(G * c.options.Ts)) < 1e-11
    # the true chain barely grows over the horizon: nothing near the overflow bound
    growth = sum(np.log10(max(1.0, float(np.max(np.sum(np.abs(a), axis=1))))) for a in ref.Ad)
    assert growth < 1.0


def test_a_balancing_that_does_not_lower_the_norm_is_not_taken() -> None:
    rng = np.random.default_rng(3)
    G = rng.normal(size=(6, 6))  # entries of one scale: balanced already
    f = balance_powers_of_two(G)
    assert np.all(np.log2(f) == np.round(np.log2(f)))  # powers of two: exact
    assert np.abs(G * (f[None, :] / f[:, None])).sum() <= np.abs(G).sum() + 1e-12


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_numpy_balancing_is_as_good_as_lapacks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    s = 10.0 ** rng.uniform(-8, 8, 7)
    G = rng.normal(size=(7, 7)) * s[:, None] / s[None, :]  # decades apart, as flat coordinates in SI units
    f = balance_powers_of_two(G)
    _, (d, _) = scipy.linalg.matrix_balance(G, permute=False, separate=True)
    ours = np.linalg.norm(G * (f[None, :] / f[:, None]), 1)
    lapack = np.linalg.norm(G * (d[None, :] / d[:, None]), 1)
    assert ours < 10.0 * lapack and ours < 1e-6 * np.linalg.norm(G, 1)


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow
def test_the_c_condensings_hold_is_re_balanced_per_stage(cylinder: Experiment) -> None:
    from flatmpc.cgen.condense import CompiledCondense
    from flatmpc.controllers.mpc_df.c_engine_rows import condense_constants

    c = cylinder.make_controller("mpc-df", engine="python", state_map_path="linear")
    K, Kd = _moved_feedback(c)
    ok, h, _ = CompiledCondense(**condense_constants(c)).hold(K, Kd)
    ref = discretize_feedback(c.maps, c.options.Ts, K, Kd)
    assert ok
    assert _rel(h["Ad"], ref.Ad) < 1e-11 and _rel(h["Bd"], ref.Bd) < 1e-11  # 1.3e-6 and 4.4e-5 unbalanced


def test_the_closed_loop_keeps_re_discretizing(cylinder: Experiment) -> None:
    c = cylinder.make_controller("mpc-df", engine="python", state_map_path="linear")
    r = cylinder.run(c)
    assert not [e for e in r.events if e.kind == "fallback"], [e.message for e in r.events][:3]
    assert c.n_hold_updates >= 80  # 107 measured; 1 before the re-balancing
    assert abs(r.x[-1, 0] - 0.20) < 1e-3  # the piston at its 0.20 m setpoint


@needs_cc
@pytest.mark.compiled
@pytest.mark.slow
def test_the_c_step_equals_the_python_step_on_the_cylinder(cylinder: Experiment) -> None:
    cp = cylinder.make_controller("mpc-df", engine="python", state_map_path="linear")
    cc = cylinder.make_controller("mpc-df", engine="auto", state_map_path="linear")
    assert cc.engine == "c", cc.engine_reason
    rp, rc = cylinder.run(cp), cylinder.run(cc)
    assert cc.n_hold_updates == cp.n_hold_updates
    np.testing.assert_allclose(rc.u, rp.u, rtol=0, atol=1e-9)  # 1.2e-13 measured (3.3e-5 without re-balancing)


def test_the_nonlinear_path_keeps_the_constructed_balancing(cylinder: Experiment) -> None:
    """Its C step evaluates the same generated exponential and squarings (not a re-balancing): the Python step
    stays that step."""
    c = cylinder.make_controller("mpc-df", engine="python", state_map_path="exact")
    assert not c.linear and not c.pred.hold_exp.rebalance
    assert cylinder.make_controller("mpc-df", engine="python", state_map_path="linear").pred.hold_exp.rebalance

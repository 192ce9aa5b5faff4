"""MPC-DF's step checks x and dbar once, before any engine; a diverging run carries the controller's diagnosis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc import Experiment
from flatmpc.compiled.codegen import find_compiler
from flatmpc.errors import DimensionError

NATURAL = Path(__file__).parent / "natural_models"
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")


@pytest.fixture(scope="module")
def bump() -> Experiment:
    return Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.05)


@pytest.fixture(scope="module")
def maglev() -> Experiment:
    return Experiment.from_model(str(NATURAL / "maglev.py"), duration=0.02)


@pytest.mark.parametrize("engine", ["python", pytest.param("c", marks=[pytest.mark.compiled, needs_cc])])
def test_a_state_of_the_wrong_shape_is_a_dimension_error_in_every_engine(bump: Experiment, engine: str) -> None:
    c = bump.make_controller("mpc-df", engine=engine)
    nb = c.n_dbar_orders * bump.system.nd
    good_x, good_d, pv = np.zeros(4), np.zeros(nb), np.zeros((c.n_preview, c.n_dbar))
    for bad in (np.zeros(5), np.zeros((4, 1)), np.zeros(3)):
        with pytest.raises(DimensionError, match=r"x must have shape \(4,\).*zs"):
            c.step(0.0, bad, good_d, pv)
    with pytest.raises(DimensionError, match=rf"dbar must have shape \({nb},\)"):
        c.step(0.0, good_x, np.zeros(nb + 1), pv)
    assert c.state.k == 0  # nothing ran
    u = c.step(0.0, good_x, good_d, pv)
    assert u.shape == (1,) and np.all(np.isfinite(u)) and c.state.k == 1


def test_the_nonlinear_map_step_checks_too(maglev: Experiment) -> None:
    c = maglev.make_controller("mpc-df")
    x = np.array([0.012, 0.0, 0.7])
    with pytest.raises(DimensionError, match=r"x must have shape \(3,\)"):
        c.step(0.0, x[:2], np.zeros(0), np.zeros((c.n_preview, c.n_dbar)))
    assert np.all(np.isfinite(c.step(0.0, x, np.zeros(0), np.zeros((c.n_preview, c.n_dbar)))))


def test_a_divergence_names_the_frozen_feedback_and_its_fix() -> None:
    """friction_link (tanh bearing friction, ws = 0.02 rad/s): the u-held prediction with K frozen at rest,
    where the friction's slope is 50x its slope in motion, loses the link at Np = 30; the run's DivergenceError
    says so, and its fix (K re-discretized along the plan) brings the link down."""
    from flatmpc.errors import DivergenceError

    exp = Experiment.from_model(str(NATURAL / "friction_link.py"), scenario="free", duration=0.5)
    with pytest.raises(DivergenceError, match=r"frozen at the operating point.*hold_update_tol=0\.05.*linearization"):
        exp.run(exp.make_controller("mpc-df"))
    r = exp.run(exp.make_controller("mpc-df", hold_update_tol=0.05, linearization="plan"))
    # from 1.2 rad to a quarter of it in 0.5 s (0.003 rad at 1.5 s), the link speed within its range
    assert np.all(np.isfinite(r.x)) and abs(r.x[-1, 0]) < 0.25 * abs(r.x[0, 0])
    assert np.max(np.abs(r.x[:, 1])) < 8.0


@pytest.mark.slow
def test_a_long_horizon_on_a_steep_friction_runs_without_numpy_warnings() -> None:
    """friction_link with its torque limit at Np = 50. With the hold's feedback evaluated at the unclipped
    input, the chain re-discretized along the plan grew past 1e308 over the horizon (3 fallbacks and some
    2600 numpy overflow warnings in 300 steps); at the held input it stays finite. Where a plan still
    overflows, the Python step's finiteness checks take it, without numpy's warnings."""
    import warnings

    exp = Experiment.from_model(str(NATURAL / "friction_link.py"), keep_going_on_divergence=True, duration=0.6)
    c = exp.make_controller("mpc-df", Np=50, engine="python")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        r = exp.run(c)
    assert c.n_fallbacks == 0 and np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.2 + 1e-9)
    assert abs(r.x[-1, 0]) < 0.05  # from 1.2 rad (0.025 rad at 0.6 s)

@pytest.mark.parametrize("name", ["mpc-df", "mpc-df-preview"])
def test_a_start_just_past_a_singular_point_is_brought_to_the_setpoint(name: str) -> None:
    """lever_link, released 2.4e-4 rad past the point where its moment arm vanishes: the input map asks for
    8e4 N there (limits +-150 N). The hold's feedback K is evaluated at the input the plant holds (clipped
    to the limits): before, K at the unclipped 8e4 N was 1.6e5, the prediction re-discretized there grew to
    1e19 over the horizon and was never replaced; every one of the 200 steps fell back."""
    exp = Experiment.from_model(str(NATURAL / "lever_link.py"))
    c = exp.make_controller(name, engine="python")
    r = exp.run(c)
    assert sum(e.kind in ("fallback", "soft_recovery") for e in c.events) <= 2
    np.testing.assert_allclose(r.x[-1], [0.3, 0.0], atol=2e-3)
    assert np.max(np.abs(r.x[:, 0])) < 1.6  # no swing over the top

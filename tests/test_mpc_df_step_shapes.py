"""MPC-DF's step checks the shapes of x and dbar once, before any engine: a DimensionError naming them."""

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

"""MPC-DF with a one-stage horizon (Np = 1) and QP rows on MIMO systems of our own.

With one stage every per-stage matrix the generated Functions exchange has one column (or one row), which
the FastFunction buffers hold as 1-D arrays: the Python step (the reference) must write them as such, and
the C step with rows must equal it. Linear state map: two carts with force limits and a soft speed limit
(tests/models_rows/two_carts.py); nonlinear state map: two lagging force actuators with tanh friction
(tests/natural_models/lagged_carts.py).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flatmpc.compiled.codegen import find_compiler
from flatmpc.experiment import Experiment

HERE = Path(__file__).parent
needs_cc = pytest.mark.skipif(find_compiler()[0] is None, reason="no C compiler")
pytestmark = pytest.mark.compiled  # the generated-C path (tests/conftest.py)


@needs_cc
@pytest.mark.parametrize("model", [
    pytest.param(HERE / "models_rows" / "two_carts.py", id="linear_two_carts",
                 marks=pytest.mark.slow),  # its C step's first compile: over 10 s
    pytest.param(HERE / "natural_models" / "lagged_carts.py", id="nonlinear_lagged_carts",
                 marks=pytest.mark.slow),  # its own C step's first compile: 10-40 s
])
def test_one_stage_with_rows_runs_in_python_and_equals_the_c_step(model: Path) -> None:
    exp = Experiment.from_model(str(model), duration=0.5)
    exp = replace(exp, scenario=replace(exp.scenario, Np=1))
    rp = exp.run(exp.make_controller("mpc-df", engine="python"))
    rc = exp.run(exp.make_controller("mpc-df", engine="c"))
    assert np.all(np.isfinite(rp.u)) and rp.u.shape == rc.u.shape
    lo = np.array([s.limits[0] for s in exp.system.inputs])
    hi = np.array([s.limits[1] for s in exp.system.inputs])
    assert np.all(rp.u >= lo - 1e-9) and np.all(rp.u <= hi + 1e-9)
    scale = float(np.max(np.abs(rp.u)))
    assert scale > 0.0
    assert float(np.max(np.abs(rc.u - rp.u))) <= 1e-9 * scale

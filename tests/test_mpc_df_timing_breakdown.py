"""MPC-DF's per-step timing breakdown books the QP backend's time as 'solve' on the iterated path too.

On a nonlinear state map with input limits (tests/natural_models/maglev.py, coil_start) the iterations
solve their QPs inside the g update; the breakdown must still put the backend's time under 'solve'.
"""

from __future__ import annotations

from pathlib import Path

from flatmpc.experiment import Experiment

MODEL = Path(__file__).with_name("natural_models") / "maglev.py"


def test_the_iterated_path_books_its_qp_time_as_solve() -> None:
    exp = Experiment.from_model(MODEL, scenario="coil_start", duration=0.02)
    c = exp.make_controller("mpc-df", profile=True)
    assert c._plan_lin is not None  # the iterated path (linearization along the plan)
    exp.run(c)
    m, g, solve, u = c.timing
    assert c.last_iterations >= 1 and c.state.qp_seconds > 0.0
    assert solve >= c.state.qp_seconds  # every backend solve of the step, plus the fallback chain's own work
    assert min(m, g, solve, u) >= 0.0

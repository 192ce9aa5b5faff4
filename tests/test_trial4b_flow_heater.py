"""A tank fed through an inline heater, started on its singular set (pump off, F = 0).

The heating gain is proportional to the pump flow F, a state: the decoupling matrix
[[Kp/tau, 0], [0, F/M]] is singular at the rig's natural start (pump off, tank at ambient).
MPC-DF and NMPC-IPOPT must leave that start within the input limits, reach the setpoint without
offset, and MPC-DF's closed-loop cost must stay near NMPC's (measured: 7.630e5 against 7.611e5).
The model, in natural units (kg/s, K, V), is written to a temporary file as a user writes one::

    tau F' = -F + Kp up                    pump command up [V], 0..10 V
    M cp T' = F cp (Th - T) - UA (T - Ta)  heater outlet temperature Th [K], Ta..368 K
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.compare import compare
from flatmpc.compare.result import ComparisonResult

MODEL = Path(__file__).with_name("natural_models") / "flow_heater.py"

LIMITS = np.array([[0.0, 293.15], [10.0, 368.0]])


@pytest.fixture(scope="module")
def comparison() -> ComparisonResult:
    return compare(str(MODEL), ["mpc-df", "nmpc-ipopt"])


@pytest.fixture(scope="module")
def runs(comparison: ComparisonResult) -> dict:
    return {r.name: r.result for r in comparison.runs}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mpc-df", "nmpc-ipopt"])
def test_leaves_the_singular_start_within_the_limits(runs: dict, name: str) -> None:
    res = runs[name]
    u, x = np.asarray(res.u), np.asarray(res.x)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(x))
    assert np.all(u >= LIMITS[0] - 1e-9) and np.all(u <= LIMITS[1] + 1e-9)
    assert u[0, 0] > 1.0  # the pump starts at once: not the last input (0 V) held on the singular set
    assert x[3, 0] > 0.05  # flow after 3 s [kg/s]
    assert np.all(x[:, 1] <= 355.0 + 0.05)  # the soft temperature limit holds


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mpc-df", "nmpc-ipopt"])
def test_reaches_the_setpoint_without_offset(runs: dict, name: str) -> None:
    x = np.asarray(runs[name].x)
    assert abs(x[-1, 0] - 0.3) < 1e-4  # kg/s
    assert abs(x[-1, 1] - 333.15) < 0.01  # K


@pytest.mark.slow
def test_mpc_df_cost_near_nmpc(comparison: ComparisonResult) -> None:
    J = {r.name: r.cost for r in comparison.runs}
    assert np.isfinite(J["mpc-df"]) and J["nmpc-ipopt"] > 0
    assert J["mpc-df"] <= 1.01 * J["nmpc-ipopt"]


def test_the_python_step_at_the_singular_start_prints_no_raw_numpy_warning() -> None:
    # the actuator rows of a plan without a state are non-finite: the loop makes that step a fallback event, and
    # numpy's "invalid value encountered" lines stay off the console
    import warnings

    from flatmpc.experiment import Experiment

    exp = Experiment.from_model(str(MODEL), duration=2.0)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        exp.run("mpc-df", engine="python")
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in seen]

"""A disturbance declared constant (every channel of with_disturbances) is estimated as a constant by default.

On a system of our own far from zero (tests/natural_models/radiant_block.py: a block at 600 K with
radiative losses, the heater power limited, the plant's convection 10 % above the model's), the
estimator built from ``estimator="ekf"`` alone makes the controllers offset-free; without it they
keep the offset.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment
from flatmpc.model_loader import load_model
from flatmpc.system import Signal

MODEL = Path(__file__).with_name("natural_models") / "radiant_block.py"
SETPOINT = 600.0


def _steady_error(result) -> float:
    return float(np.max(np.abs(result.state("T")[-30:] - SETPOINT)) / SETPOINT)


def test_with_disturbances_declares_its_channels_constant() -> None:
    module = load_model(MODEL).module
    assert not module.build_nominal().states[0].constant
    (load,) = module.build().disturbances
    assert load.name == "T_load" and load.constant
    with pytest.raises(ConfigurationError, match="constant must be True or False"):
        Signal(ca.SX.sym("d"), constant="yes")  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["mpc-df", "dfff", pytest.param("nmpc-ipopt", marks=pytest.mark.slow)])
def test_the_default_estimator_makes_the_loop_offset_free(name: str) -> None:
    est = Experiment.from_model(MODEL, estimator="ekf", sensors={"temperature": 0.0})
    res = est.run(name)
    assert _steady_error(res) < 1e-6
    # the estimated load is the model's missing convection at the setpoint: -dh A (T - Ta) / C
    assert res.estimate.entry("T_load")[-1] == pytest.approx(-1.5 * 0.06 * (SETPOINT - 295.0) / 900.0, rel=1e-4)
    assert _steady_error(Experiment.from_model(MODEL).run(name)) > 1e-5  # the plain loop keeps the offset

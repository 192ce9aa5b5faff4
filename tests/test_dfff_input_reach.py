"""DF-FF puts an input on its limit where the law asks beyond what the input gives there (InputGuard.reach,
MPC-DF's decision), instead of holding the last input.

System: a diode-like heater element, P = V Is (exp(V / V0) - 1), bonded to a plate, ambient in kelvin,
voltage limited to [0, 24] V. dP/dV = 0 at V = 0: the decoupling is singular there. DF-FF with a bandwidth
too fast for Ts = 2 s (flatmpc warns) asks for negative power once the plate reaches its setpoint; the input
map's answer is the singular V = 0, where the old fallback held the last input, 24 V (full power), for the
rest of the run: the plate ended 17 K above its 350 K setpoint.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from flatmpc.experiment import Experiment
from flatmpc.model_loader import LoadedModel, load_model
from flatmpc.references import Setpoint
from flatmpc.scenario import CostWeights, Scenario
from flatmpc.system import FlatSystem


def _heater() -> FlatSystem:
    return load_model(str(Path(__file__).with_name("natural_models") / "diode_plate.py")).system


def test_dfff_puts_the_voltage_on_its_limit_instead_of_holding_full_power() -> None:
    system = _heater()
    scenario = Scenario(cost=CostWeights(Q={"Te": 0.01, "Tp": 1.0}, R=1e-2), Ts=2.0, Np=10, duration=600.0,
                        x0={"Te": 335.0, "Tp": 330.0}, road="zero", reference=Setpoint({"plate": 350.0}),
                        dfff_bandwidth=20.0)
    exp = Experiment.from_model(LoadedModel(system.name, Path(__file__), system, scenario, sys.modules[__name__]))
    r = exp.run("dfff")
    kinds = [e.kind for e in r.events]
    assert "singular" not in kinds
    clips = [e for e in r.events if e.kind == "clip"]
    assert clips and all("v's direction" in e.message for e in clips)
    assert abs(r.x[-1, 1] - 350.0) < 0.5, r.x[-1, 1]   # it ended 17 K above with the last input held
    assert np.all(r.u >= 0.0) and np.all(r.u <= 24.0)

"""Fault injection, plant parameters: a value that is not finite or not physical (a negative or zero
mass) is refused once, up front, with one message naming the parameter and what is admissible, whether
it is the model's default, a plant value, a dispersed sample or the vector given to a simulation.
"""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc.errors import ConfigurationError
from flatmpc.experiment import Experiment
from flatmpc.simulation import simulate
from flatmpc.sweep import load_spec, run_sweep
from flatmpc.system import Parameter

DECLARED = MODEL_SRC_NO_D.replace('Parameter(b, 2.0, "1/kg", "input gain")',
                                  'Parameter(b, 2.0, "1/kg", "input gain", positive=True)').replace(
    'Parameter(k, 3.0, "1/s^2", "spring to the base")',
    'Parameter(k, 3.0, "1/s^2", "spring to the base", range=(0.0, 10.0))')


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_model(tmp_path_factory.mktemp("model"), DECLARED)


@pytest.mark.parametrize(("plant", "needle"), [
    ({"ms": -100.0}, "parameter 'ms' must be > 0 [kg] (sprung (chassis) mass), received -100.0"),
    ({"ms": 0.0}, "parameter 'ms' must be > 0 [kg]"),
    ({"cs": -1.0}, "parameter 'cs' must be in [0, inf] [N s/m]"),
    ({"ms": ("normal", 1.0, 2.0)}, "parameter 'ms' must be > 0"),  # a dispersion: the same check, the same words
])
def test_unphysical_plant_values_of_the_quarter_car(plant: dict, needle: str) -> None:
    with pytest.raises(ConfigurationError, match=needle.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                       .replace("]", r"\]")):
        exp = Experiment.from_model("quarter_car", duration=0.05, plant_parameters=plant)
        for seed in range(20):  # the normal draw goes negative for some seed
            exp.realize(seed)


@pytest.mark.parametrize("controller", ["passive", "lqr"])
def test_nan_or_negative_parameter_given_to_a_simulation(model: Path, controller: str) -> None:
    exp = Experiment.from_model(model, duration=0.05)
    for value, needle in ((math.nan, "'b' must be finite and > 0"), (-2.0, "'b' must be > 0"),
                          (12.0, r"'k' must be in \[0, 10\]")):
        name = "b" if "'b'" in needle else "k"
        p = exp.system.params(**{n: v for n, v in (("b", 2.0), ("k", 3.0))})
        p[exp.system.parameter_names.index(name)] = value
        with pytest.raises(ConfigurationError, match=needle) as info:
            simulate(exp.system, exp.make_controller(controller), None, 0.05, exp.scenario.Ts, x0=exp.x0, p=p)
        assert "gains or poles" not in str(info.value)


def test_sweep_with_an_unphysical_plant_value_is_refused_before_any_run(model: Path, tmp_path: Path) -> None:
    spec = load_spec(f'model = "{model.as_posix()}"\ncontrollers = ["passive"]\nduration = 0.05\n[grid]\n'
                     '"plant.b" = [2.0, -1.0]\n')
    with pytest.raises(ConfigurationError, match="'b' must be > 0"):
        run_sweep(spec, tmp_path / "out", serial=True, progress=False)
    assert not (tmp_path / "out").exists()


def test_declarations_and_defaults() -> None:
    x = ca.SX.sym("m")
    assert Parameter(x, 1.0).admissible() == "finite"  # nothing declared: any finite value, as before
    assert Parameter(x, -1.0).value == -1.0
    with pytest.raises(ConfigurationError, match=r"default value of parameter 'm' must be > 0 \[kg\]"):
        Parameter(x, -1.0, "kg", positive=True)
    with pytest.raises(ConfigurationError, match="range must be"):
        Parameter(x, 1.0, range=(2.0, 1.0))
    par = Parameter(x, 1.0, "kg", range=(0.0, float("inf")))
    assert par.check(0.0) == 0.0 and par.range == (0.0, math.inf)
    with pytest.raises(ConfigurationError, match="must be finite"):
        par.check(float("nan"))
    assert np.isfinite(par.check(np.float64(3.5)))

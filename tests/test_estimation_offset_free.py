"""Offset-free control through the estimator: a constant 10 % parameter error on a system of our own
(notebooks/models/positioner.py, the plant's spring 10 % stiffer than the model's). The load channel
added by with_disturbances is estimated as a constant; MPC-DF, NMPC and DF-FF, built through their public
factories, then end on the setpoint (below 1e-6 of it), and without the estimator they show the offset."""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.experiment import Experiment
from flatmpc.model_loader import load_model

pytestmark = pytest.mark.slow  # its closed loops with the estimator take 17 s to set up

CONTROLLERS = ("mpc-df", "nmpc-ipopt", "dfff")


@pytest.fixture(scope="module")
def model(repo_root):
    return load_model(repo_root / "notebooks" / "models" / "positioner.py")


@pytest.fixture(scope="module")
def es(model):
    return model.module


@pytest.fixture(scope="module")
def runs(model, es):
    exact_sensors = {"position": 0.0, "force": 0.0}  # noise-free sensors: the steady state is exact
    plain = Experiment.from_model(model)
    est = Experiment.from_model(model, estimator=es.estimator_options(), sensors=exact_sensors)
    return {(name, kind): exp.run(name) for name in CONTROLLERS for kind, exp in (("plain", plain), ("est", est))}


def _steady_error(result, setpoint: float) -> float:
    """|q - q_ref| / q_ref over the last second."""
    q = result.state("q")
    return float(np.max(np.abs(q[-100:] - setpoint)) / setpoint)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_offset_free_with_the_estimated_load(runs, es, name) -> None:
    res = runs[(name, "est")]
    assert _steady_error(res, es.SETPOINT) < 1e-6
    # the estimated load is the spring error at the setpoint: -(k_plant - k_model) q / m
    assert res.estimate.entry("w_load")[-1] == pytest.approx(-10.0 * es.SETPOINT / 2.0, rel=1e-6)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_the_plain_controllers_show_the_offset(runs, es, name) -> None:
    assert _steady_error(runs[(name, "plain")], es.SETPOINT) > 1e-2


def test_with_disturbances_adds_the_channels(es) -> None:
    from flatmpc.system import with_disturbances

    nominal = es.build_nominal()
    aug = with_disturbances(nominal, inputs=["u"], states={"w": (-5.0, 5.0)})
    assert aug.disturbance_names == ("u_offset", "w_load")
    assert aug.name == "positioner_dist"
    f = aug.f(np.zeros(3), [0.0], [1.0, 2.0], aug.p_default)
    tau = aug.p_default[aug.parameter_names.index("tau")]
    assert float(f[2]) == pytest.approx(1.0 / tau)  # u + u_offset drives the lag
    assert float(f[1]) == pytest.approx(2.0)  # the load on w'
    assert aug.sensors.names == nominal.sensors.names

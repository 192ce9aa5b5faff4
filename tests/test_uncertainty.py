"""Plant != model and measurements (flatmpc.uncertainty and the simulator's hooks), fixed seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.experiment import Experiment
from flatmpc.uncertainty import Dispersion, MeasurementModel, parse_plant_parameters, sample_plant_parameters

OWN_MODEL = Path(__file__).with_name("test_sweep_system.py")


@pytest.fixture(scope="module")
def own_exp() -> Experiment:
    return Experiment.from_model(OWN_MODEL)


def test_dispersion_validation() -> None:
    with pytest.raises(ConfigurationError, match="std must be >= 0"):
        Dispersion("normal", 1.0, -0.1)
    with pytest.raises(ConfigurationError, match="lo <= hi"):
        Dispersion("uniform", 1.2, 0.8)
    with pytest.raises(UnknownOptionError):
        Dispersion("triangular", 0.0, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="expected a number"):
        parse_plant_parameters({"m": ("uniform", 0.8)})
    assert parse_plant_parameters({"m": ["uniform", 0.8, 1.2]})["m"] == Dispersion("uniform", 0.8, 1.2)


def test_sampling_is_per_seed_and_per_parameter(own_exp: Experiment) -> None:
    system = own_exp.system
    spec = {"m": ("uniform", 0.8, 1.2), "k": ("normal", 1.0, 0.05), "c": 2.5}
    p1, s1 = sample_plant_parameters(system, spec, seed=7)
    p2, s2 = sample_plant_parameters(system, spec, seed=7)
    p3, _ = sample_plant_parameters(system, spec, seed=8)
    assert np.array_equal(p1, p2) and s1 == s2 and not np.array_equal(p1, p3)
    nominal = dict(zip(system.parameter_names, system.p_default, strict=True))
    assert 0.8 * nominal["m"] <= s1["m"] <= 1.2 * nominal["m"]
    assert s1["c"] == 2.5 and p1[system.parameter_names.index("e")] == nominal["e"]
    # a parameter's draw does not depend on which others are dispersed
    _, only_m = sample_plant_parameters(system, {"m": ("uniform", 0.8, 1.2)}, seed=7)
    assert only_m["m"] == s1["m"]
    with pytest.raises(UnknownOptionError, match="mass_typo"):
        sample_plant_parameters(system, {"mass_typo": 1.0}, seed=0)
    # the uniform factors cover the interval (2000 seeds)
    f = np.array([sample_plant_parameters(system, {"m": ("uniform", 0.8, 1.2)}, s)[1]["m"] for s in range(2000)])
    f /= nominal["m"]
    assert f.min() >= 0.8 and f.max() <= 1.2 and abs(f.mean() - 1.0) < 0.01


def test_noise_models() -> None:
    with pytest.raises(ConfigurationError, match=">= 0"):
        MeasurementModel({"x1": -1e-3})
    with pytest.raises(ConfigurationError, match="bandwidth"):
        MeasurementModel({"x1": 1e-3}, kind="band_limited")
    with pytest.raises(ConfigurationError, match="delay"):
        MeasurementModel({}, delay=-1)
    n = 200_000
    white = MeasurementModel({"x1": 0.02}, seed=3).noise("x1", n, 0.005)
    assert abs(white.std() / 0.02 - 1) < 0.01 and abs(np.corrcoef(white[1:], white[:-1])[0, 1]) < 0.01
    bl = MeasurementModel({"x1": 0.02}, kind="band_limited", bandwidth=5.0, seed=3).noise("x1", n, 0.005)
    a = np.exp(-2 * np.pi * 5.0 * 0.005)
    assert abs(bl.std() / 0.02 - 1) < 0.03
    assert abs(np.corrcoef(bl[1:], bl[:-1])[0, 1] - a) < 0.01
    assert np.array_equal(MeasurementModel({"x1": 0.02}).noise("x2", 5, 0.01), np.zeros(5))


def test_controller_sees_noisy_delayed_state_plant_keeps_truth(own_exp: Experiment) -> None:
    meas = MeasurementModel({"x1": 1e-3, "x2": 1e-2, "d": 1e-3}, delay=2, seed=5)
    exp = Experiment.from_model(own_exp.model, measurement=meas)
    res = exp.run("lqr")
    xm = np.asarray(res.metadata["x_measured"])
    N = res.n_steps
    noise_x1 = meas.with_seed(0).noise("x1", N + 1, res.Ts)  # the run seed (default 0) seeds the noise
    for k in (0, 1, 2, 3, 17, N - 1):
        j = max(k - 2, 0)
        assert xm[k, 0] == pytest.approx(res.x[j, 0] + noise_x1[j], abs=1e-15)
    assert res.metadata["measurement"]["seed"] == 0 and res.metadata["seed"] == 0
    other = exp.run("lqr", realization=exp.realize(4))
    assert other.metadata["measurement"]["seed"] == 4 and not np.array_equal(other.x, res.x)
    # the same run without noise differs, and a noise-free model reproduces the exact run bit for bit
    exact = own_exp.run("lqr")
    assert not np.array_equal(exact.x, res.x)
    same = Experiment.from_model(own_exp.model, measurement=MeasurementModel({})).run("lqr")
    assert np.array_equal(exact.x, same.x)
    with pytest.raises(UnknownOptionError, match="measured signal"):
        Experiment.from_model(own_exp.model, measurement=MeasurementModel({"x9": 1.0})).run("lqr")


def test_plant_parameters_reach_the_plant_not_the_controller(own_exp: Experiment) -> None:
    exp = Experiment.from_model(own_exp.model, plant_parameters={"m": ("uniform", 0.6, 0.7)})
    r = exp.realize(11)
    res = exp.run("dfff", realization=r)
    i = exp.system.parameter_names.index("m")
    assert res.p[i] == r.sampled["m"] and res.metadata["plant_parameters"] == dict(r.sampled)
    assert res.metadata["model_p"][i] == exp.system.p_default[i]
    # the controller is the nominal one: with the nominal plant the run is the exact one
    nominal = exp.run("dfff", realization=exp.realize(11).__class__(11, exp.system.p_default.copy(), {}, None))
    assert np.allclose(nominal.x, own_exp.run("dfff").x, rtol=0, atol=1e-12)
    assert not np.allclose(res.x, nominal.x, atol=1e-6)


def test_inner_loop_uses_the_model_parameters(own_exp: Experiment) -> None:
    """With input_hold='inner_loop' the linearizing loop is the controller's: nominal p in the input map."""
    base = Experiment.from_model(own_exp.model, input_hold="inner_loop")
    pert = Experiment.from_model(own_exp.model, input_hold="inner_loop", plant_parameters={"m": 3.0, "e": 0.6})
    res = pert.run("dfff")
    u = res.u[5]
    # u logged at t_k is the input map at (x_k, v_k, dbar_k) with the nominal parameters
    maps = base.maps
    dbar = np.concatenate([res.d[5, j, :] for j in range(maps.n_dbar_orders)])
    u_nom = float(maps.input_map(res.x[5], res.v[5], dbar, base.system.p_default))
    u_plant = float(maps.input_map(res.x[5], res.v[5], dbar, res.p))
    assert u[0] == pytest.approx(u_nom, rel=1e-9) and abs(u_nom - u_plant) > 1e-3


def test_quarter_car_dfff_cancellation_artefact_disappears() -> None:
    """DF-FF's 1e-12 m tire deflection is an artefact of perfect knowledge."""
    perfect = Experiment.from_model("quarter_car", duration=2.0)
    unc = Experiment.from_model(
        "quarter_car", duration=2.0, plant_parameters={"ms": ("uniform", 0.8, 1.2), "kt": ("uniform", 0.9, 1.1)},
        measurement=MeasurementModel({"zs": 1e-4, "zu": 1e-4, "vs": 1e-3, "vu": 1e-3}),
    )
    td0 = perfect.run("dfff").quantity("tire_deflection")
    td1 = unc.run("dfff", realization=unc.realize(3)).quantity("tire_deflection")
    rms0, rms1 = np.sqrt(np.mean(td0**2)), np.sqrt(np.mean(td1**2))
    assert rms0 < 1e-10
    assert rms1 > 1e-6


def test_scenario_validates_plant_parameters_and_measurement(own_exp: Experiment) -> None:
    from dataclasses import replace

    with pytest.raises(ConfigurationError, match="lo <= hi"):
        replace(own_exp.scenario, plant_parameters={"m": ("uniform", 1.2, 0.8)})
    with pytest.raises(ConfigurationError, match="MeasurementModel"):
        replace(own_exp.scenario, measurement={"x1": 1e-3})  # type: ignore[arg-type]
    exp = Experiment.from_model(own_exp.model, plant_parameters={"m": ("uniform", 0.8, 1.2)})
    first, again = exp.run("lqr"), exp.run("lqr")  # no realization: seed 0, the same plant each time
    assert first.metadata["seed"] == 0 and np.array_equal(first.x, again.x)
    assert first.metadata["plant_parameters"]["m"] == exp.realize(0).sampled["m"]

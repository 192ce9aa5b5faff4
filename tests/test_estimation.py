"""flatmpc.sensors and flatmpc.estimation: the sensors declared on a model, the augmented model, the filters'
step, the closed loop with an estimator (the result's estimate, its files), and the EKF's consistency on the
quarter car with its declared sensors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, NameClashError, UnknownOptionError
from flatmpc.estimation import DisturbanceModel, EstimatorOptions, estimation_metrics, make_estimator
from flatmpc.estimation.model import chain_matrix
from flatmpc.experiment import Experiment
from flatmpc.sensors import Sensor, SensorSet, parse_sensor_spec
from flatmpc.simulation import SimulationOptions, SimulationResult


@pytest.fixture(scope="module")
def qc(loaded_model):
    return loaded_model("quarter_car").system


# ---------------------------------------------------------------------------------------------- sensors
def test_quarter_car_declares_its_sensors(qc) -> None:
    sens = qc.sensors
    assert sens.names == ("suspension_deflection", "chassis_acceleration", "wheel_acceleration")
    std = sens.noise_std(0.005)  # density * sqrt(200 Hz / 2)
    np.testing.assert_allclose(std, [1e-4, 2e-2, 5e-2])
    y = np.asarray(sens.measurement_function(qc)([0.01, 0.0, 0.0, 0.0], [0.0], [0.0], qc.p_default)).ravel()
    ks, kns, ms = (qc.p_default[qc.parameter_names.index(n)] for n in ("ks", "kns", "ms"))
    assert y[0] == pytest.approx(0.01)
    assert y[1] == pytest.approx(-(ks * 0.01 + kns * 0.01**3) / ms)


def test_sensor_set_choices_and_errors(qc) -> None:
    sens = qc.sensors.select({"wheel_acceleration": 1e-3, "suspension_deflection": None})
    assert sens.names == ("wheel_acceleration", "suspension_deflection")
    assert sens.sensors[0].noise_density == 1e-3
    with pytest.raises(UnknownOptionError):
        qc.sensors.select(["tire_force"])
    with pytest.raises(ConfigurationError):
        SensorSet([Sensor("suspension_deflection", 1e-5)], rate=300.0).period_steps(0.005)
    assert SensorSet([Sensor("suspension_deflection", 1e-5)], rate=100.0).period_steps(0.005) == 2
    with pytest.raises(NameClashError):
        SensorSet([Sensor("zs", 1e-5, expression=qc.x[0])]).expressions(qc)
    assert parse_sensor_spec("a,b=2e-3") == {"a": None, "b": 2e-3}
    with pytest.raises(ConfigurationError):
        parse_sensor_spec("a=-1")
    # noise: one stream per sensor, seeded
    n1, n2 = qc.sensors.noise(50, 0.005), qc.sensors.with_seed(1).noise(50, 0.005)
    assert n1.shape == (50, 3) and not np.allclose(n1, n2)
    np.testing.assert_array_equal(n1, qc.sensors.noise(50, 0.005))


def test_options_validation() -> None:
    with pytest.raises(UnknownOptionError):
        EstimatorOptions(kind="mhe")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError):
        DisturbanceModel("constant", orders=2)
    with pytest.raises(ConfigurationError):
        SimulationOptions(sensors=SensorSet([Sensor("x", 1.0)]))  # sensors without an estimator
    from flatmpc.uncertainty import MeasurementModel

    with pytest.raises(ConfigurationError):
        SimulationOptions(estimator="ekf", measurement=MeasurementModel({"zs": 1e-4}))
    with pytest.raises(UnknownOptionError):
        SimulationOptions(estimator="kalman")


def test_chain_matrix() -> None:
    np.testing.assert_array_equal(chain_matrix(3, 0.0), [[0, 1, 0], [0, 0, 1], [0, 0, 0]])
    A = chain_matrix(2, 2.0)  # (s + 2)^2 = s^2 + 4 s + 4
    np.testing.assert_allclose(A, [[0, 1], [-4, -4]])


def test_augmented_model_and_step(qc) -> None:
    est = make_estimator(EstimatorOptions(preview="chain"), qc, Ts=0.005, n_dbar_orders=3, n_preview=4)
    m = est.model
    assert m.names == ("zs", "vs", "zu", "vu", "zr", "zr_d1", "zr_d2")
    # dbar and the preview from the chain: a road moving at zr' = 0.1 m/s, zr'' = 2 m/s^2
    s0 = np.array([0.0, 0.0, 0.0, 0.0, 0.01, 0.1, 2.0])
    est.reset(np.zeros(4), s0)
    np.testing.assert_allclose(est.dbar_hat, [0.01, 0.1, 2.0])
    t = 0.005 * 2
    np.testing.assert_allclose(est.preview[1], [0.01 + 0.1 * t + t * t, 0.1 + 2.0 * t, 2.0], rtol=1e-12)
    # a predict-only step moves the chain exactly (Taylor, pure integrators)
    est.step(np.zeros(3), np.zeros(1), True, False)
    np.testing.assert_allclose(est.s[4:], [0.01 + 0.1 * 0.005 + 0.005**2, 0.1 + 2.0 * 0.005, 2.0], rtol=1e-12)
    assert np.all(np.isfinite(est.P)) and np.allclose(est.P, est.P.T)
    hold = make_estimator("ekf", qc, Ts=0.005, n_dbar_orders=3, n_preview=4)  # the default preview: d held
    hold.reset(np.zeros(4), s0)
    np.testing.assert_array_equal(hold.preview, np.tile([0.01, 0.0, 0.0], (4, 1)))


def test_held_preview_is_a_trajectory_on_two_roads(loaded_model) -> None:
    """preview="hold" on the half car (two disturbances, three orders): each d is held over the horizon and its
    derivatives there are zero, so every previewed sample is a point of one signal that stays put; dbar itself keeps
    the estimated derivatives."""
    hc = loaded_model("half_car").system
    sens = SensorSet([Sensor("front_suspension_deflection", 1e-5), Sensor("rear_suspension_deflection", 1e-5),
                      Sensor("chassis_acceleration", 2e-3), Sensor("pitch_acceleration", 2e-3)])
    est = make_estimator("ekf", hc, sensors=sens, Ts=0.005, n_dbar_orders=3, n_preview=5)
    m = est.model
    assert m.names[hc.nx:] == ("zrf", "zrf_d1", "zrf_d2", "zrr", "zrr_d1", "zrr_d2")
    s0 = np.zeros(len(m.names))
    s0[hc.nx:] = [0.02, 0.5, 30.0, -0.01, -0.2, 10.0]
    est.reset(np.zeros(hc.nx), s0)
    np.testing.assert_allclose(est.dbar_hat, [0.02, -0.01, 0.5, -0.2, 30.0, 10.0])  # derivative-major
    np.testing.assert_array_equal(est.preview, np.tile([0.02, -0.01, 0.0, 0.0, 0.0, 0.0], (5, 1)))
    rng = np.random.default_rng(3)
    for _ in range(3):  # the compiled step gives the same: d held, derivatives zero, on every sample
        est.step(rng.normal(0.0, 1e-3, sens.ny), np.zeros(hc.nu), True, True)
        np.testing.assert_array_equal(est.preview[:, :2], np.tile(est.dbar_hat[:2], (5, 1)))
        np.testing.assert_array_equal(est.preview[:, 2:], 0.0)
        assert np.all(est.dbar_hat[2:] != 0.0)


def test_ekf_and_ukf_agree_on_a_nearly_linear_model(qc) -> None:
    """The same measurements: the two estimates differ by far less than their std (the damper's |dv| dv is the
    only nonlinearity near the origin)."""
    outs, stds = [], []
    for kind in ("ekf", "ukf"):
        est = make_estimator(kind, qc, Ts=0.005, n_dbar_orders=3)
        est.reset(np.zeros(4))
        rng = np.random.default_rng(0)
        for k in range(50):
            est.step(rng.normal(0.0, [1e-4, 2e-2, 5e-2]), np.zeros(1), k > 0, True)
        outs.append(est.s.copy())
        stds.append(np.sqrt(np.diag(est.P)))
    assert np.all(np.abs(outs[0] - outs[1]) < 0.1 * stds[0])
    np.testing.assert_allclose(stds[0], stds[1], rtol=0.05)


# ---------------------------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def bump_runs(loaded_model):
    out = {}
    for kind in ("ekf", "ukf"):
        exp = Experiment.from_model(loaded_model("quarter_car"), scenario="highway_bump", estimator=kind)
        out[kind] = [exp.run("dfff", realization=exp.realize(seed)) for seed in (0, 1, 2)]
    return out


def test_closed_loop_keeps_the_estimate(bump_runs) -> None:
    res = bump_runs["ekf"][0]
    est = res.estimate
    N = res.n_steps
    assert est.s.shape == (N, 7) and est.P.shape == (N, 7, 7) and est.y.shape == (N, 3)
    assert est.measured.all() and np.all(est.step_time > 0)
    assert res.metadata["sensors"]["seed"] == 0
    assert bump_runs["ekf"][1].metadata["sensors"]["seed"] == 1  # the run's seed draws the sensors' noise
    # the controller received the estimate: DF-FF's u differs from the exact-state run
    assert not np.allclose(est.s[:, :4], res.x[:N])


def test_ekf_is_consistent_on_the_quarter_car(bump_runs) -> None:
    """The estimation error within its own 3-sigma bound on at least 99 % of the samples (every entry: the states
    and the road with its derivatives), on fixed seeds."""
    for kind, runs in bump_runs.items():
        for res in runs:
            m = estimation_metrics(res)
            assert m.within_3sigma_all >= 0.99, (kind, res.metadata["seed"], m.within_3sigma)
            assert 0.2 < m.nees < 2.0


def test_result_files_keep_the_estimate(bump_runs, tmp_path) -> None:
    res = bump_runs["ekf"][0].truncated(40)
    back = SimulationResult.load(res.save(tmp_path / "r.npz"))
    np.testing.assert_array_equal(back.estimate.P, res.estimate.P)
    assert back.estimate.names == res.estimate.names
    back = SimulationResult.load(res.save(tmp_path / "r.csv"))
    np.testing.assert_array_equal(back.estimate.s, res.estimate.s)
    np.testing.assert_allclose(back.estimate.std, res.estimate.std, rtol=1e-15)


def test_multi_rate_sensors(loaded_model) -> None:
    exp = Experiment.from_model(loaded_model("quarter_car"), scenario="highway_bump", estimator="ekf",
                                sensor_rate=100.0, duration=0.2)
    res = exp.run("dfff")
    assert res.estimate.measured.tolist() == [k % 2 == 0 for k in range(res.n_steps)]


def test_experiment_refuses_sensors_without_an_estimator(loaded_model) -> None:
    with pytest.raises(ConfigurationError):
        Experiment.from_model(loaded_model("quarter_car"), sensors=["suspension_deflection"])
    with pytest.raises(UnknownOptionError):
        Experiment.from_model(loaded_model("quarter_car"), estimator="ekf", sensors=["tire_force"])


def test_compare_reports_estimation(loaded_model) -> None:
    from flatmpc.compare import compare

    res = compare("quarter_car", ["dfff", "passive"], duration=0.3, estimator="ekf")
    rows = {m: v for m, _, v in res.rows()}
    assert "estimator step median" in rows and rows["estimation error rms zr"][0] is not None
    assert any("estimator ekf" in h for h in res.header)
    assert "estimation" in res.as_dict()["controllers"][0]


def test_inner_loop_hold(loaded_model) -> None:
    """The paper scenario's inner loop: the estimator predicts with v held and the input map, as the plant."""
    exp = Experiment.from_model(loaded_model("quarter_car"), estimator="ekf", duration=0.5)
    assert exp.options.input_hold == "inner_loop"
    res = exp.run("dfff")
    m = estimation_metrics(res)
    assert m.within_3sigma_all >= 0.99
    assert dataclasses.asdict(exp.options.sensors)["rate"] is None


# ---------------------------------------------------------------------------------------------- sweep
def test_sweep_with_an_estimator_axis(tmp_path) -> None:
    """The same plant with exact and with estimated states (a grid axis), the estimator's tuning from the spec."""
    from flatmpc.sweep import run_sweep
    from flatmpc.sweep.spec import SpecError, load_spec

    text = (
        'model = "quarter_car"\nscenario = "highway_bump"\ncontrollers = ["dfff"]\nduration = 0.3\n'
        '[grid]\nestimator = ["none", "ekf"]\n[plant]\nms = ["uniform", 0.8, 1.2]\n'
        '[estimator_options]\nbandwidth = 2.0\n[sensors]\nsuspension_deflection = 1e-5\nwheel_acceleration = 5e-3\n'
    )
    table = run_sweep(load_spec(text), tmp_path / "out", serial=True, progress=False)
    assert list(table["estimator"]) == ["none", "ekf"] and list(table["outcome"]) == ["completed"] * 2
    assert table["p_ms"].iloc[0] == table["p_ms"].iloc[1]  # one plant, two views of it
    est = table[table["estimator"] == "ekf"].iloc[0]
    assert 0.0 < est["est_within_3sigma"] <= 1.0 and est["estimator_step_median"] > 0
    assert "est_rms_zr" in table.columns and "J_plant" in table.columns
    assert "suspension_deflection_limit_violations" in table.columns
    with pytest.raises(SpecError):
        load_spec(text.replace('estimator = ["none", "ekf"]', 'estimator = ["none", "mhe"]'))
    with pytest.raises(SpecError):
        load_spec(text.replace('[grid]\nestimator = ["none", "ekf"]\n', ""))  # sensors without an estimator


def test_bench_row_with_an_estimator() -> None:
    """``estimator=ekf`` is a bench row key: the row runs on the estimate, the estimator's step is reported apart."""
    from flatmpc.bench import run_bench
    from flatmpc.bench.specs import BenchOptions, CaseSpec

    with pytest.raises(UnknownOptionError):
        CaseSpec.parse("dfff@estimator=mhe")
    rep = run_bench(["dfff", "dfff@estimator=ekf"], BenchOptions(model="quarter_car", steps=60, repeat=1, warmup=10))
    rows = {r.label: r for r in rep.rows}
    est = rows["dfff@estimator=ekf"]
    assert est.estimator is not None and est.estimator.median > 0 and rows["dfff"].estimator is None
    assert est.as_dict()["estimator_step_time_s"]["median"] == est.estimator.median
    assert "est us" in rep.table()

"""simulate and compare warn when the estimator's disturbance chains follow signals faster than the sensors'
Nyquist frequency: a 10 Hz chain (the default before it followed the sensors' rate) on a reactor sampled every
2 s makes the estimated feed flow and its derivative noise, and MPC-DF's heater chatters between its limits (0
and 15 kW) with a 0.017 mol/L offset. The default chain (10 Hz, at most a tenth of the sensors' rate: 0.05 Hz
here) gets no warning."""

from __future__ import annotations

import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from flatmpc.cli import main
from flatmpc.cli._estimation import estimator_bandwidth_warning

FAST = ("road=\"zero\", estimator=EstimatorOptions(kind=\"{kind}\", disturbances={{\"Fin\": "
        "DisturbanceModel(\"chain\", bandwidth=10.0)}}),")
"""The scenario's estimator with a 10 Hz chain given (replaces ``road="zero",`` in REACTOR)."""

REACTOR = textwrap.dedent('''
    """Heated stirred reactor, 2 A -> B with an Arrhenius rate; heater power Q, flat output c."""
    import casadi as ca
    from flatmpc import CostWeights, FlatSystem, Parameter, Scenario, Signal
    from flatmpc.estimation import DisturbanceModel, EstimatorOptions
    from flatmpc.sensors import Sensor

    def build():
        c, T, Q, Fin = ca.SX.sym("c"), ca.SX.sym("T"), ca.SX.sym("Q"), ca.SX.sym("Fin")
        V, F, cf, Tf, k0, ER, dH, rcp, UA, Ta = (ca.SX.sym(n) for n in
            ("V", "F", "cf", "Tf", "k0", "ER", "dH", "rcp", "UA", "Ta"))
        r = k0 * ca.exp(-ER / T) * c**2
        D = (F + Fin) / V
        return FlatSystem(
            name="heated_reactor",
            states=[Signal(c, "mol/L", "concentration", (0.5, 1.4)), Signal(T, "K", "temperature", (325.0, 370.0))],
            inputs=[Signal(Q, "W", "heater power", (-5000.0, 25000.0))],
            disturbances=[Signal(Fin, "L/s", "feed flow change", (-0.01, 0.01))],
            parameters=[Parameter(V, 10.0, "L"), Parameter(F, 0.1, "L/s"), Parameter(cf, 2.0, "mol/L"),
                        Parameter(Tf, 320.0, "K"), Parameter(k0, 1.66e7, "L/(mol s)"), Parameter(ER, 7217.0, "K"),
                        Parameter(dH, 2.0e4, "J/mol"), Parameter(rcp, 4184.0, "J/(L K)"), Parameter(UA, 20.0, "W/K"),
                        Parameter(Ta, 300.0, "K")],
            dynamics=[D * (cf - c) - r, D * (Tf - T) + dH / rcp * r + (Q - UA * (T - Ta)) / (rcp * V)],
            flat_output=[c], output_names=["conc"],
            sensors=[Sensor("T", 0.05, description="thermocouple")])

    def scenario():
        return Scenario(cost=CostWeights(Q={"c": 1e4, "T": 0.25}, R=1e8), Ts=2.0, Np=10, duration=6.0,
                        x0={"c": 1.0, "T": 339.94}, road="zero", dfff_bandwidth=0.05, limits={"Q": (0.0, 15000.0)})
''')


def _system(constant: bool = False) -> SimpleNamespace:
    return SimpleNamespace(disturbances=[SimpleNamespace(name="Fin", constant=constant)])


def _meta(disturbances: dict, rate: float | None = None) -> dict:
    return {"estimator": {"kind": "ekf", "disturbances": disturbances}, "sensors": {"rate": rate}}


def test_warning_compares_the_chain_with_the_sensors_nyquist_frequency() -> None:
    fast = {"Fin": {"kind": "chain", "bandwidth": 10.0, "intensity": None}}
    msg = estimator_bandwidth_warning(_system(), _meta(fast), Ts=2.0)  # a 10 Hz chain, sampled at 0.5 Hz
    assert msg is not None and "Nyquist frequency 0.25 Hz: Fin (10 Hz)" in msg and "'Fin': 'constant'" in msg, msg
    assert estimator_bandwidth_warning(_system(), _meta(fast), Ts=0.005) is None  # 100 Hz Nyquist
    assert estimator_bandwidth_warning(_system(), _meta(fast, rate=10.0), Ts=0.005) is not None  # sensors at 10 Hz
    for Ts, rate in ((2.0, None), (0.005, 10.0), (0.005, None)):  # the default follows the sensors' rate
        assert estimator_bandwidth_warning(_system(), _meta({}, rate=rate), Ts=Ts) is None
        unset = {"Fin": {"kind": "chain", "bandwidth": None, "intensity": None}}
        assert estimator_bandwidth_warning(_system(), _meta(unset, rate=rate), Ts=Ts) is None
    slow = {"Fin": {"kind": "chain", "bandwidth": 0.01, "intensity": None}}
    assert estimator_bandwidth_warning(_system(), _meta(slow), Ts=2.0) is None
    tuned = {"Fin": {"kind": "chain", "bandwidth": 10.0, "intensity": 1e-9}}  # the intensity given, not derived
    assert estimator_bandwidth_warning(_system(), _meta(tuned), Ts=2.0) is None
    assert estimator_bandwidth_warning(_system(constant=True), _meta({}), Ts=2.0) is None
    assert estimator_bandwidth_warning(_system(), {"estimator": None}, Ts=2.0) is None


def test_simulate_and_compare_warn_on_the_slow_reactor(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "heated_reactor.py"
    model.write_text(REACTOR.replace('road="zero",', FAST.format(kind="ekf")))
    assert main(["simulate", "--model", str(model), "--controller", "dfff"]) == 0
    out, err = capfd.readouterr()
    warns = [ln for ln in err.splitlines() if ln.startswith("warning: the ekf's disturbance chains")]
    assert len(warns) == 1 and "Fin (10 Hz)" in warns[0], out + err
    assert main(["compare", "--model", str(model), "--controllers", "dfff", "--no-plots"]) == 0
    out, err = capfd.readouterr()
    assert sum(ln.startswith("warning: the ekf's disturbance chains") for ln in (out + err).splitlines()) == 1
    default = tmp_path / "heated_reactor_default.py"
    default.write_text(REACTOR)
    assert main(["simulate", "--model", str(default), "--controller", "dfff", "--estimator", "ekf"]) == 0
    out, err = capfd.readouterr()
    assert "disturbance chains" not in out + err  # the default chain follows the sensors' rate
    assert main(["simulate", "--model", str(default), "--controller", "dfff"]) == 0  # no estimator: no warning
    out, err = capfd.readouterr()
    assert "disturbance chains" not in out + err


def _run(s: list[list[float]], P: list | None = None) -> SimpleNamespace:
    import numpy as np

    arr = np.array(s, dtype=float)
    n = arr.shape[1]
    cov = np.array(P, dtype=float) if P is not None else np.tile(np.eye(n), (arr.shape[0], 1, 1))
    est = SimpleNamespace(kind="ukf", names=("c", "T", "Fin", "Fin_d1"), s=arr, P=cov)
    return SimpleNamespace(estimate=est, t=2.0 * np.arange(arr.shape[0] + 1))


def _reactor_system() -> SimpleNamespace:
    sig = SimpleNamespace
    return SimpleNamespace(states=[sig(name="c", range=(0.5, 1.4), unit="mol/L"), sig(name="T", range=(325.0, 370.0),
                                                                                         unit="K")],
                           disturbances=[sig(name="Fin", range=(-0.01, 0.01), unit="L/s", constant=False)])


def test_estimate_warning_names_the_first_lost_step() -> None:
    import numpy as np

    from flatmpc.cli._estimation import estimate_warning

    good = [[1.0, 340.0, 0.0, 0.0], [0.99, 341.0, 0.005, 0.0]]
    assert estimate_warning(_run(good), _reactor_system()) is None
    assert estimate_warning(SimpleNamespace(estimate=None, t=np.zeros(1))) is None
    nan = [*good, [np.nan, np.nan, 0.0, 0.0]]
    P = np.tile(np.eye(4), (3, 1, 1))
    P[1, 1, 1] = -5.0  # lost positive definiteness the step before
    msg = estimate_warning(_run(nan, P.tolist()))
    assert msg is not None and "not finite from step 2 (t = 4 s) on (c, T)" in msg, msg
    assert "negative eigenvalue from step 1 (t = 2 s)" in msg, msg
    far = [*good, [1.0, 340.0, 0.05, 0.0]]  # Fin 0.05 L/s: beyond [-0.03, 0.03] (the range plus its width)
    msg = estimate_warning(_run(far), _reactor_system())
    assert msg is not None and "estimate of Fin left its declared range [-0.01, 0.01] L/s" in msg, msg
    assert "at step 2 (t = 4 s)" in msg, msg
    near = [*good, [1.0, 340.0, 0.02, 0.0]]  # outside the range, within its width: not reported
    assert estimate_warning(_run(near), _reactor_system()) is None


def test_simulate_names_the_estimator_before_the_divergence(tmp_path: Path,
                                                            capfd: pytest.CaptureFixture[str]) -> None:
    # the UKF with a 10 Hz chain on the reactor: the estimated feed flow leaves its range at step 1, DF-FF's v
    # turns non-finite later; the warning comes before the divergence error
    model = tmp_path / "heated_reactor.py"
    model.write_text(REACTOR.replace("duration=6.0", "duration=30.0").replace('road="zero",', FAST.format(kind="ukf")))
    rc = main(["simulate", "--model", str(model), "--controller", "dfff"])
    _, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.startswith("warning: the ukf's estimate")]
    assert len(lines) == 1 and "estimate of Fin left its declared range" in lines[0], err
    if rc != 0:
        assert err.index(lines[0]) < err.index("flatmpc simulate: error:"), err


def test_sensors_on_a_model_without_sensors_is_refused(capfd: pytest.CaptureFixture[str]) -> None:
    argv = ["--model", "two_tank", "--estimator", "ekf", "--sensors", "h_lower=0.01"]
    assert main(["simulate", "--controller", "dfff", *argv]) == 2
    _, err = capfd.readouterr()
    assert "'two_tank' declares none" in err and "sensors=[Sensor('h_lower', 0.01)]" in err, err
    assert main(["compare", "--controllers", "dfff", "--no-plots", *argv]) == 2
    _, err = capfd.readouterr()
    assert "'two_tank' declares none" in err, err

"""What the sensors cannot see (flatmpc.estimation.observability), and the warning that says so instead of blaming
the model.

Two carts on a rail joined by a hardening spring, a force on the first: a sensor of the spring's deflection alone
leaves the pair's common position and speed unobserved; one on the first cart's position too observes every state.
The quarter car's own sensors (suspension travel, two accelerations) leave the common offset of the chassis, the
wheel and the road, and their common speed where the road's chain holds its rate.
"""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc import FlatSystem
from flatmpc.cli._estimation import inconsistency_warning
from flatmpc.estimation import make_estimator
from flatmpc.estimation.metrics import EstimationMetrics
from flatmpc.estimation.observability import direction_text, observable_basis, unobservable_directions
from flatmpc.model_loader import load_model


def _carts(tmp_path, sensor: str) -> FlatSystem:
    """The two carts (CARTS_MODEL) with one sensor, e.g. ``Sensor("x1", 1e-4)``."""
    model = tmp_path / "carts.py"
    model.write_text(CARTS_MODEL.replace("SENSOR", sensor))
    return load_model(str(model)).system


def _directions(system: FlatSystem, points: int = 3) -> list[dict[str, float]]:
    est = make_estimator("ekf", system, Ts=0.01, n_dbar_orders=0)
    rng = np.random.default_rng(3)
    pts = [(rng.uniform(-0.05, 0.05, est.model.ns), rng.uniform(-10.0, 10.0, est.model.nw)) for _ in range(points)]
    return unobservable_directions(est.model, est.p, pts)


def test_a_position_sensor_observes_every_state(tmp_path):
    assert _directions(_carts(tmp_path, 'Sensor("x1", 1e-4, description="cart 1 position")')) == []


def test_the_deflection_alone_leaves_two_directions(tmp_path):
    dirs = _directions(_carts(tmp_path, 'Sensor("deflection", 1e-4, description="spring deflection")'))
    assert sorted(direction_text(d) for d in dirs) == ["v1 + v2", "x1 + x2"]


def test_the_quarter_cars_sensors_leave_the_common_offset_and_speed():
    system = load_model("quarter_car").system
    est = make_estimator("ekf", system, Ts=0.005, n_dbar_orders=3)
    pts = [(np.zeros(est.model.ns), np.zeros(est.model.nw)),
           (np.r_[0.01, 0.1, 0.005, -0.2, 0.004, 0.05, 1.0], np.array([500.0]))]
    texts = sorted(direction_text(d) for d in unobservable_directions(est.model, est.p, pts))
    assert texts == ["vs + vu + zr_d1", "zs + zu + zr"]


def test_the_observable_basis_of_a_chain():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])  # position, speed
    assert observable_basis(A, np.array([[1.0, 0.0]])).shape == (2, 2)  # position sensed: both
    assert observable_basis(A, np.array([[0.0, 1.0]])).shape == (2, 1)  # speed sensed: not the position
    assert observable_basis(A, np.zeros((0, 2))).shape == (2, 0)


def _metrics(shares: dict[str, float]) -> EstimationMetrics:
    return EstimationMetrics(rms=dict.fromkeys(shares, 0.0), peak=dict.fromkeys(shares, 0.0), within_3sigma=shares,
                             within_3sigma_all=min(shares.values()), nees=40.0, step_median=0.0, step_p99=0.0,
                             step_max=0.0)


def test_the_warning_names_what_the_sensors_miss_and_what_the_model_misses():
    system = load_model("quarter_car").system
    dirs = [{"zs": 1.0, "zu": 1.0, "zr": 1.0}, {"vs": 1.0, "vu": 1.0, "zr_d1": 1.0}]
    text = inconsistency_warning(_metrics({"zs": 0.2, "vs": 0.99, "zu": 0.3, "vu": 0.99}), system, "ekf", dirs)
    assert text is not None and "the sensors do not observe zs + zu + zr" in text
    assert "vs + vu" not in text  # its states are consistent
    assert "zs, zu lies within 3 sigma on 20.0 %, 30.0 %" in text and "with_disturbances" not in text
    both = inconsistency_warning(_metrics({"zs": 0.2, "vs": 0.1, "zu": 0.99, "vu": 0.99}), system, "ekf", dirs[:1])
    assert both is not None and "do not observe zs + zu + zr" in both and "vs on 10.0 %" in both
    assert "with_disturbances" in both  # vs is observed: its bias is the model's
    assert inconsistency_warning(_metrics({"zs": 0.99, "vs": 0.99, "zu": 0.99, "vu": 0.99}), system, "ekf",
                                 dirs) is None


@pytest.mark.parametrize("d, text", [({"a": 1.0, "b": -1.0}, "a - b"), ({"a": -0.5, "b": 1.0}, "-0.5 a + b")])
def test_direction_text(d, text):
    assert direction_text(d) == text


CARTS_MODEL = '''
import casadi as ca

from flatmpc import FlatSystem, Parameter, Quantity, Signal
from flatmpc.sensors import Sensor


def build():
    x1, v1, x2, v2, F = (ca.SX.sym(n) for n in ("x1", "v1", "x2", "v2", "F"))
    m1, m2, k, kn = (ca.SX.sym(n) for n in ("m1", "m2", "k", "kn"))
    f = k * (x1 - x2) + kn * (x1 - x2) ** 3
    return FlatSystem(
        name="spring_carts",
        states=[Signal(x1, "m", "cart 1", (-1.0, 1.0)), Signal(v1, "m/s", "cart 1 speed", (-2.0, 2.0)),
                Signal(x2, "m", "cart 2", (-1.0, 1.0)), Signal(v2, "m/s", "cart 2 speed", (-2.0, 2.0))],
        inputs=[Signal(F, "N", "force on cart 1", (-100.0, 100.0))],
        parameters=[Parameter(m1, 2.0, "kg"), Parameter(m2, 3.0, "kg"), Parameter(k, 400.0, "N/m"),
                    Parameter(kn, 4.0e4, "N/m^3")],
        dynamics=[v1, (F - f) / m1, v2, f / m2],
        flat_output=[x2],
        quantities=[Quantity("deflection", x1 - x2, "m")],
        sensors=[SENSOR],
    )
'''


def test_a_run_records_what_its_sensors_miss():
    """The road as one chain entry (what a controller without preview reads): a common speed of the chassis and the
    wheel moves them against the road, which the tire's deflection sees; their common offset with the road stays."""
    from flatmpc.experiment import Experiment

    exp = Experiment.from_model("quarter_car", scenario="highway_bump", duration=0.05, estimator="ekf")
    dirs = exp.run("passive").metadata["estimator_unobservable"]
    assert [direction_text(d) for d in dirs] == ["zs + zu + zr"]

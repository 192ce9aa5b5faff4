"""AxleRoad: one road under the front and the rear axle, the rear delayed by wheelbase / speed."""

from __future__ import annotations

import numpy as np
import pytest

from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.roads import Bump, Disturbance, ISO8608Road, PaperRoad, ZeroDisturbance, resolve_road
from flatmpc.roads.axles import AxleRoad

BUMP = Bump(height=0.08, length=3.0, speed=25.0, start=0.2)
ISO = ISO8608Road("C", speed=20.0, duration=3.0, seed=5, n_waves=40, taper=0.3)


@pytest.mark.parametrize("road", [BUMP, ISO], ids=["bump", "iso8608"])
def test_rear_is_the_front_delayed_at_every_order(road: Disturbance) -> None:
    ax = AxleRoad(road, wheelbase=2.8)
    assert isinstance(ax, Disturbance) and ax.nd == 2 and ax.max_order == road.max_order
    assert ax.delay == pytest.approx(2.8 / road.speed, rel=1e-15)  # type: ignore[attr-defined]
    t = np.linspace(-0.5, 3.5, 801)
    for order in range(ax.max_order + 1):
        both = ax.evaluate(t, order)
        assert both.shape == (t.size, order + 1, 2)
        for k, shift in ((0, 0.0), (1, ax.delay)):
            ref = road.evaluate(t - shift, order)[:, :, 0]
            tol = 1e-12 * np.max(np.abs(ref), axis=0)  # the same sums, in another batch
            assert np.all(np.abs(both[:, :, k] - ref) <= tol), (order, k)
    assert np.all(np.isfinite(ax.evaluate(np.array([-1e6, 1e6]), ax.max_order)))


def test_rear_derivatives_are_the_time_derivatives_of_the_rear_height() -> None:
    ax = AxleRoad(ISO, wheelbase=2.6)
    t = np.linspace(0.4, 2.6, 301)
    h = 1e-5
    v, vp, vm = ax.evaluate(t, 3), ax.evaluate(t + h, 2), ax.evaluate(t - h, 2)
    for j in range(1, 4):
        fd = (vp[:, j - 1, 1] - vm[:, j - 1, 1]) / (2 * h)
        assert np.max(np.abs(fd - v[:, j, 1])) < 1e-4 * np.max(np.abs(v[:, j, 1]))


def test_the_rear_wheel_meets_the_bump_later() -> None:
    ax = AxleRoad(BUMP, wheelbase=2.8)
    t = np.arange(0.0, 1.0, 1e-3)
    h = ax.evaluate(t, 0)[:, 0, :]
    peak_front, peak_rear = t[np.argmax(h[:, 0])], t[np.argmax(h[:, 1])]
    assert peak_rear - peak_front == pytest.approx(0.112, abs=1.5e-3)
    assert np.max(h[:, 1]) == pytest.approx(np.max(h[:, 0]))
    assert np.all(h[t < 0.2 + 0.112, 1] == 0.0)
    assert ax.name == "bump-axles"


def test_speed_of_a_road_without_one_and_an_agreeing_speed() -> None:
    ax = AxleRoad(PaperRoad(), wheelbase=3.0, speed=15.0)
    assert ax.delay == pytest.approx(0.2)
    assert AxleRoad(BUMP, wheelbase=2.8, speed=25.0).delay == AxleRoad(BUMP, wheelbase=2.8).delay


def test_invalid_arguments_say_what_to_do() -> None:
    with pytest.raises(ConfigurationError, match=r"has no speed attribute.*Give speed="):
        AxleRoad(PaperRoad(), wheelbase=2.8)
    with pytest.raises(ConfigurationError, match="speed = 20 m/s but road 'bump' is driven at 25 m/s"):
        AxleRoad(BUMP, wheelbase=2.8, speed=20.0)
    with pytest.raises(ConfigurationError, match="wheelbase must be > 0"):
        AxleRoad(BUMP, wheelbase=0.0)
    with pytest.raises(ConfigurationError, match="wheelbase must be finite"):
        AxleRoad(BUMP, wheelbase=float("nan"))
    with pytest.raises(ConfigurationError, match="speed must be > 0"):
        AxleRoad(PaperRoad(), wheelbase=2.8, speed=-1.0)
    with pytest.raises(DimensionError, match=r"one channel.*nd = 2"):
        AxleRoad(ZeroDisturbance(2), wheelbase=2.8, speed=10.0)
    with pytest.raises(ConfigurationError, match=r"must be a Disturbance.*received str"):
        AxleRoad("bump", wheelbase=2.8)
    with pytest.raises(ConfigurationError, match="order"):
        AxleRoad(BUMP, wheelbase=2.8).evaluate(np.zeros(2), BUMP.max_order + 1)


def test_resolve_road_takes_it_for_two_channels_only() -> None:
    ax = AxleRoad(BUMP, wheelbase=2.8)
    assert resolve_road(ax, 2) is ax
    with pytest.raises(DimensionError, match="2 channel"):
        resolve_road(ax, 1)

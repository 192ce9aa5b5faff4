"""One road seen by the two axles of a vehicle: the rear wheel meets the front's profile later.

Call contract
-------------
::

    road = AxleRoad(Bump(height=0.08, length=3.0, speed=25.0), wheelbase=2.8)
    values = road.evaluate(t, order)       # (nt, order + 1, 2): [..., 0] front, [..., 1] rear

A vehicle at constant ``speed`` [m/s] with the axles ``wheelbase`` [m] apart meets every point of
the road at the rear wheel ``delay = wheelbase / speed`` seconds after the front wheel, so

    d_front(t) = road(t),      d_rear(t) = road(t - delay)

and, the delay being constant, every time derivative of the rear channel is the front's derivative
of the same order delayed by the same amount: ``d_rear^(j)(t) = road^(j)(t - delay)``. Both
channels are evaluated by the wrapped road itself, so they agree to every order it supports
(``max_order`` is the wrapped road's). Before the wrapped road's support the rear channel is flat,
as the wrapped road is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError
from flatmpc.roads._common import check_order, check_positive, time_grid
from flatmpc.roads.base import Disturbance

__all__ = ["AxleRoad"]

_SPEED_RTOL = 1e-12


@dataclass(frozen=True)
class AxleRoad:
    """A one-channel road as the front and rear channels of a two-axle vehicle.

    Parameters
    ----------
    road : Disturbance
        The profile under the front wheel, one channel (``nd == 1``), e.g. a
        :class:`~flatmpc.roads.Bump` or an :class:`~flatmpc.roads.ISO8608Road`.
    wheelbase : float
        Distance between the front and the rear axle [m], > 0.
    speed : float or None
        Vehicle speed [m/s], > 0. None: the wrapped road's own ``speed`` (a Bump's, an ISO 8608
        road's); a road without one needs it here. When both are given they must agree.

    Attributes
    ----------
    nd : int
        2 (front, rear).
    max_order : int
        The wrapped road's.
    """

    nd: ClassVar[int] = 2
    road: Any
    wheelbase: float
    speed: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.road, Disturbance):
            raise ConfigurationError(
                f"AxleRoad: road must be a Disturbance (e.g. Bump(...), ISO8608Road(...)), received "
                f"{type(self.road).__name__}. Build the road first and wrap it."
            )
        if self.road.nd != 1:
            raise DimensionError(
                f"AxleRoad: the wrapped road must have one channel (the profile under the front wheel), "
                f"received {self.road.name!r} with nd = {self.road.nd}. Wrap a one-channel road."
            )
        object.__setattr__(self, "wheelbase", check_positive("AxleRoad", "wheelbase", self.wheelbase, "m"))
        own = getattr(self.road, "speed", None)
        if self.speed is None:
            if own is None:
                raise ConfigurationError(
                    f"AxleRoad: road {self.road.name!r} has no speed attribute, so the rear axle's delay "
                    "wheelbase / speed is unknown; received speed=None. Give speed=<vehicle speed in m/s>."
                )
            object.__setattr__(self, "speed", check_positive("AxleRoad", "road.speed", own, "m/s"))
        else:
            v = check_positive("AxleRoad", "speed", self.speed, "m/s")
            if own is not None and abs(float(own) - v) > _SPEED_RTOL * max(abs(v), 1.0):
                raise ConfigurationError(
                    f"AxleRoad: speed = {v:g} m/s but road {self.road.name!r} is driven at {float(own):g} m/s; "
                    "the delay of the rear axle must use the road's speed. Omit speed or give the road's."
                )
            object.__setattr__(self, "speed", v)

    @property
    def max_order(self) -> int:
        """Highest derivative order: the wrapped road's."""
        return int(self.road.max_order)

    @property
    def name(self) -> str:
        """The wrapped road's name with ``-axles`` (``"bump-axles"``)."""
        return f"{self.road.name}-axles"

    @property
    def delay(self) -> float:
        """Time between the front and the rear wheel reaching a point of the road, wheelbase / speed [s]."""
        return float(self.wheelbase) / float(self.speed)  # type: ignore[arg-type]

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        """Front and rear road height and their time derivatives.

        Parameters
        ----------
        t : array_like, shape (nt,)
            Times [s].
        order : int
            Highest derivative returned, ``0 <= order <= max_order``.

        Returns
        -------
        numpy.ndarray, shape (nt, order + 1, 2)
            ``[k, j, 0]`` the j-th derivative of the front road at ``t[k]`` [m/s^j], ``[k, j, 1]``
            the rear's, the front's at ``t[k] - delay``.
        """
        tt = time_grid(t)
        j = check_order(order, self.max_order, "AxleRoad")
        both = np.asarray(self.road.evaluate(np.concatenate([tt, tt - self.delay]), j), dtype=float)
        out = np.empty((tt.size, j + 1, 2))
        out[:, :, 0] = both[: tt.size, :, 0]
        out[:, :, 1] = both[tt.size :, :, 0]
        return out

"""What an estimator gave the controller at each step: the estimate, its covariance's diagonal, names.

Logged by :func:`flatmpc.simulation.simulate` with an estimator (``SimulationResult.estimate``) and
saved / loaded with the result (:meth:`flatmpc.simulation.SimulationResult.save`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from flatmpc.errors import DimensionError, UnknownOptionError

__all__ = ["EstimateLog", "name_index"]


def name_index(kind: str, name: str, names: tuple[str, ...]) -> int:
    """The index of ``name`` in ``names``; UnknownOptionError listing them when it is not there."""
    if name not in names:
        raise UnknownOptionError(kind, name, names)
    return names.index(name)


@dataclass(frozen=True, eq=False)
class EstimateLog:
    """What an estimator gave the controller at each of the N steps (:mod:`flatmpc.estimation`).

    Attributes
    ----------
    kind : str
        The estimator (``"ekf"``, ``"ukf"``).
    names : tuple of str
        The augmented estimate's entries: the states, then each disturbance's chain (``zr``,
        ``zr_d1``, ...).
    s : numpy.ndarray, shape (N, ns)
        The estimate the controller used at t_k (after the update with y_k) [units of the entries].
    P : numpy.ndarray, shape (N, ns, ns)
        Its covariance.
    sensor_names : tuple of str
    y : numpy.ndarray, shape (N, ny)
        The measurement taken at t_k (noise included; zeros where none was taken).
    measured : numpy.ndarray, shape (N,), bool
        Whether a measurement arrived at t_k (multi-rate sensors).
    innovation : numpy.ndarray, shape (N, ny)
        y_k - y_hat_k (zeros without a measurement).
    step_time : numpy.ndarray, shape (N,)
        The estimator's own time per step [s] (``perf_counter_ns`` around its step, apart from
        the controller's ``step_time``).
    """

    kind: str
    names: tuple[str, ...]
    s: np.ndarray
    P: np.ndarray
    sensor_names: tuple[str, ...]
    y: np.ndarray
    measured: np.ndarray
    innovation: np.ndarray
    step_time: np.ndarray

    def __post_init__(self) -> None:
        n, ns = np.shape(self.s) if np.ndim(self.s) == 2 else (-1, -1)
        ny = len(self.sensor_names)
        for name, shape in (("s", (n, len(self.names))), ("P", (n, ns, ns)), ("y", (n, ny)), ("measured", (n,)),
                            ("innovation", (n, ny)), ("step_time", (n,))):
            if np.shape(getattr(self, name)) != shape:
                raise DimensionError(f"EstimateLog.{name}: expected shape {shape}, received "
                                     f"{np.shape(getattr(self, name))}.")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "sensor_names", tuple(self.sensor_names))

    @property
    def std(self) -> np.ndarray:
        """The std of each entry, sqrt(diag P), shape (N, ns)."""
        return np.sqrt(np.maximum(np.diagonal(self.P, axis1=1, axis2=2), 0.0))

    def entry(self, name: str) -> np.ndarray:
        """The estimate of one entry by name, shape (N,)."""
        return self.s[:, name_index("estimate entry", name, self.names)]

    def truncated(self, n: int) -> EstimateLog:
        """The first n steps."""
        return replace(self, s=self.s[:n].copy(), P=self.P[:n].copy(), y=self.y[:n].copy(),
                       measured=self.measured[:n].copy(), innovation=self.innovation[:n].copy(),
                       step_time=self.step_time[:n].copy())

    def _meta(self) -> dict[str, Any]:
        return {"kind": self.kind, "names": list(self.names), "sensor_names": list(self.sensor_names)}

    def _csv_columns(self) -> list[str]:
        return ([f"{n}_hat" for n in self.names] + [f"{n}_std" for n in self.names]
                + [f"{n}_meas" for n in self.sensor_names] + ["estimator_step_time"])

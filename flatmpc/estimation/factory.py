"""The estimator protocol and the factory that builds a filter for one closed loop.

Call contract
-------------
``make_estimator(spec, system, *, sensors, Ts, n_dbar_orders, n_preview, hold, maps, p, substeps,
input_limits) -> Estimator``: ``spec`` is a kind (``"ekf"``, ``"ukf"``) or
:class:`~flatmpc.estimation.options.EstimatorOptions`; the estimator is built for a controller
that reads ``n_dbar_orders`` orders of dbar and ``n_preview`` preview rows, on a plant with the
input hold ``hold`` (what ``w`` in :meth:`Estimator.step` is: u for ``"zoh"``, [v; u] for
``"inner_loop"``). :func:`flatmpc.simulation.simulate` calls it when its options name an
estimator; every heavy step (the symbolic model, Jacobians, the C build) happens here.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from flatmpc.estimation.options import EstimatorOptions, as_options
from flatmpc.sensors import SensorSet, resolve_sensors
from flatmpc.system import FlatSystem

__all__ = ["Estimator", "make_estimator", "resolve_sensors"]


@runtime_checkable
class Estimator(Protocol):
    """What the simulator needs from an estimator (the attributes are buffers, :mod:`.kalman`)."""

    name: str
    names: tuple[str, ...]
    n_dbar: int
    n_preview: int
    s: np.ndarray
    P: np.ndarray
    x_hat: np.ndarray
    dbar_hat: np.ndarray
    preview: np.ndarray
    innovation: np.ndarray

    def reset(self, x0: np.ndarray, s0: np.ndarray | None = None) -> None:
        """Start from x0 (the chains at zero), or from the whole augmented s0."""
        ...

    def step(self, y: np.ndarray, w: np.ndarray, predict: bool, update: bool) -> None:
        """Predict with w held over the last step, update with the measurement y."""
        ...


def make_estimator(
    spec: str | EstimatorOptions,
    system: FlatSystem,
    *,
    sensors: SensorSet | None = None,
    Ts: float,
    n_dbar_orders: int,
    n_preview: int = 0,
    hold: str = "zoh",
    maps: object = None,
    p: np.ndarray | None = None,
    substeps: int = 4,
    input_limits: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    fast_mode: str | None = None,
) -> Estimator:
    """The filter ``spec`` for ``system`` (module docstring).

    Parameters
    ----------
    spec : {"ekf", "ukf"} or EstimatorOptions
    system : FlatSystem
        The controller's model (its disturbances become chains, :mod:`.model`).
    sensors : SensorSet, optional
        Default: ``system.sensors``.
    Ts : float
        Control sample time [s].
    n_dbar_orders, n_preview : int
        What the controller reads (``controller.n_dbar_orders``, ``controller.n_preview``).
    hold : {"zoh", "inner_loop"}
        The plant's input hold.
    maps : FlatnessMaps, optional
        Needed for ``"inner_loop"``.
    p : numpy.ndarray, optional
        The model's parameters (default ``system.p_default``).
    substeps : int
        RK4 substeps per step (the plant's).
    input_limits : (u_min, u_max), optional
        The inner loop's saturation.
    fast_mode : {"auto", "buffer", "compiled"}, optional
        Overrides the options' evaluation path.

    Raises
    ------
    UnknownOptionError
        An unknown kind, or a name in the options the system does not have.
    ConfigurationError
        No sensors, or options the model cannot take.
    """
    from dataclasses import replace

    from flatmpc.estimation.kalman import ExtendedKalmanFilter, UnscentedKalmanFilter
    from flatmpc.estimation.model import build_model

    opts = as_options(spec)
    if fast_mode is not None:
        opts = replace(opts, fast_mode=fast_mode)
    sens = resolve_sensors(system, sensors)
    sens.period_steps(Ts)  # a rate the control rate can take, before any work
    model = build_model(system, sens, opts, Ts=Ts, n_dbar_orders=n_dbar_orders, n_preview=n_preview, hold=hold,
                        maps=maps, substeps=substeps, input_limits=input_limits)
    pv = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
    cls = ExtendedKalmanFilter if opts.kind == "ekf" else UnscentedKalmanFilter
    return cls(model, pv, opts)

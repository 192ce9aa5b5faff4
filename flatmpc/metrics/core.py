"""Performance metrics of one closed-loop run, and the shared closed-loop cost J.

Call contract
-------------
::

    m = compute_metrics(result, comfort_quantity="chassis_acceleration", skip=0.0)   # -> Metrics
    print(metrics_table([("MPC-DF", m1), ("DF-FF", m2)]))
    J = closed_loop_cost(result, Q, R, quantity_weights={"chassis_acceleration": 1.0})  # -> float

Sampling conventions (see :mod:`flatmpc.simulation.result` for the fields)
-------------------------------------------------------------------------
* ``result.q[k]`` and ``result.u[k]`` belong to t_k = ``result.t[k]``, k = 0 .. N-1. Peaks are
  ``max_k |q_k|`` and RMS values ``sqrt(mean_k q_k^2)`` over the samples with t_k >= skip (for a
  uniform grid this is the time-average over the analysed window).
* Energies are rectangle-rule integrals ``sum_k P_k * Ts`` of the sampled ``actuator_power``
  quantity [W] (u is held over each step; P also depends on the state, which varies within it,
  so this is accurate to O(Ts)).
* The comfort figure is the ISO 2631-1 W_k-weighted RMS (:mod:`flatmpc.metrics.iso2631`) of the
  comfort quantity: the whole record is filtered from t_0 and the RMS taken over t_k >= skip.
* ``closed_loop_cost`` is ``sum_{k=0}^{N-1} x_k' Q x_k + v_k' R v_k + q_k' W q_k`` with x the plant
  state at the sample (regulation to the origin), v the flat controller's auxiliary input and q
  the logged quantities at (x_k, u_k, d_k) (W diagonal, ``CostWeights.quantities``): the same
  stage cost MPC-DF and NMPC minimise, so it compares them on one scale. With ``reference=``
  (and ``maps=``) the errors x_k - x_ref,k and v_k - v_ref,k are weighed instead.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.metrics.iso2631 import weighted_rms

__all__ = ["DEFAULT_COMFORT_QUANTITY", "Metrics", "SignalStats", "closed_loop_cost", "compute_metrics",
           "input_aliases", "metrics_table"]

DEFAULT_COMFORT_QUANTITY = "chassis_acceleration"
POWER_QUANTITY = "actuator_power"


@dataclass(frozen=True)
class SignalStats:
    """Peak and RMS of one signal over the analysed window.

    Attributes
    ----------
    name : str
        Quantity or input name.
    unit : str
        Unit of ``peak`` and ``rms`` ("" when the result does not say).
    peak : float
        ``max |s_k|`` [unit].
    rms : float
        ``sqrt(mean s_k^2)`` [unit].
    """

    name: str
    unit: str
    peak: float
    rms: float

    def __post_init__(self) -> None:
        for k in ("peak", "rms"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and v >= 0) or math.isnan(v):
                raise ConfigurationError(f"SignalStats({self.name!r}).{k} must be a number >= 0, received {v!r}.")


@dataclass(frozen=True)
class Metrics:
    """Metrics of one closed-loop run (see the module docstring for how each is computed).

    Attributes
    ----------
    system_name, controller_name : str
        From the result.
    window : tuple of float
        Analysed time window ``(skip, t_N)`` [s].
    quantities : tuple of SignalStats
        Peak and RMS of every performance quantity, in the result's order.
    inputs : tuple of SignalStats
        Peak and RMS of every input (units from the result's metadata, "" when absent).
    comfort_quantity : str or None
        Quantity used for the comfort figure (None when there is none).
    comfort_wk_rms : float or None
        ISO 2631-1 W_k-weighted RMS of the comfort quantity [its unit, m/s^2 for an acceleration].
    actuator_energy : float or None
        ``integral |actuator_power| dt`` [J] (None without an ``actuator_power`` quantity).
    actuator_positive_energy : float or None
        ``integral max(actuator_power, 0) dt`` [J]: the energy the actuator must supply (the rest
        is absorbed, i.e. the actuator acts as a damper).
    input_aliases : tuple of str
        Inputs whose log equals a quantity's of the same unit (the motor voltage V and a quantity
        ``voltage``): :meth:`rows` lists them once, under the quantity's name.
    """

    system_name: str
    controller_name: str
    window: tuple[float, float]
    quantities: tuple[SignalStats, ...]
    inputs: tuple[SignalStats, ...]
    comfort_quantity: str | None = None
    comfort_wk_rms: float | None = None
    actuator_energy: float | None = None
    actuator_positive_energy: float | None = None
    input_aliases: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "quantities", tuple(self.quantities))
        object.__setattr__(self, "inputs", tuple(self.inputs))
        object.__setattr__(self, "input_aliases", tuple(self.input_aliases))
        names = [s.name for s in self.quantities]
        if len(set(names)) != len(names):
            raise ConfigurationError(f"Metrics: quantity names must be unique, received {names}.")
        if (self.comfort_quantity is None) != (self.comfort_wk_rms is None):
            raise ConfigurationError("Metrics: comfort_quantity and comfort_wk_rms are given together or not at all.")
        if (self.actuator_energy is None) != (self.actuator_positive_energy is None):
            raise ConfigurationError("Metrics: both actuator energies are given together or not at all.")

    @property
    def duration(self) -> float:
        """Length of the analysed window [s]."""
        return self.window[1] - self.window[0]

    def quantity(self, name: str) -> SignalStats:
        """Stats of one quantity (or, failing that, one input) by name.

        Raises
        ------
        UnknownOptionError
            No quantity or input has that name.
        """
        for s in (*self.quantities, *self.inputs):
            if s.name == name:
                return s
        raise UnknownOptionError("quantity", name, [s.name for s in (*self.quantities, *self.inputs)])

    def peak(self, name: str) -> float:
        """Peak ``max |.|`` of a quantity or input [its unit]."""
        return self.quantity(name).peak

    def rms(self, name: str) -> float:
        """RMS of a quantity or input [its unit]."""
        return self.quantity(name).rms

    def rows(self) -> list[tuple[str, str, float | None]]:
        """``(metric, unit, value)`` rows in display order (what :func:`metrics_table` prints)."""
        out: list[tuple[str, str, float | None]] = []
        for kind, items in (("quantity", self.quantities), ("input", self.inputs)):
            for s in items:
                if kind == "input" and (s.name in self.input_aliases or any(q.name == s.name for q in self.quantities)):
                    continue  # the same signal as a quantity: listed once, under the quantity's name
                out.append((f"peak {s.name}", s.unit, s.peak))
                out.append((f"rms {s.name}", s.unit, s.rms))
        if self.comfort_quantity is not None:
            unit = next((s.unit for s in self.quantities if s.name == self.comfort_quantity), "")
            out.append((f"Wk-rms {self.comfort_quantity}", unit, self.comfort_wk_rms))
        if self.actuator_energy is not None:
            out.append(("actuator energy |P|", "J", self.actuator_energy))
            out.append(("actuator energy P>0", "J", self.actuator_positive_energy))
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (plain floats, strings, lists and dicts; no numpy types)."""
        return {
            "system": self.system_name,
            "controller": self.controller_name,
            "window_s": [float(self.window[0]), float(self.window[1])],
            "quantities": {s.name: {"unit": s.unit, "peak": float(s.peak), "rms": float(s.rms)}
                           for s in self.quantities},
            "inputs": {s.name: {"unit": s.unit, "peak": float(s.peak), "rms": float(s.rms)} for s in self.inputs},
            "comfort": None if self.comfort_quantity is None else {
                "quantity": self.comfort_quantity, "wk_rms": float(self.comfort_wk_rms)},  # type: ignore[arg-type]
            "actuator_energy_J": None if self.actuator_energy is None else float(self.actuator_energy),
            "actuator_positive_energy_J": (
                None if self.actuator_positive_energy is None else float(self.actuator_positive_energy)
            ),
        }

    def table(self, label: str | None = None) -> str:
        """Aligned text table of this run alone (column titled ``label`` or the controller name)."""
        return metrics_table([(label or self.controller_name, self)])


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}"


def metrics_table(runs: Sequence[tuple[str, Metrics]], *, relative_to: str | None = None) -> str:
    """An aligned text table comparing runs: one row per metric, one column per run.

    Parameters
    ----------
    runs : sequence of (label, Metrics)
        Column label and metrics of each run; labels must be unique.
    relative_to : str, optional
        Label of a run to compare against: each other cell also shows the change in percent
        ``100 * (value / reference - 1)``.

    Returns
    -------
    str
        The table, lines joined by newlines; metrics a run lacks show ``-``.
    """
    if not runs:
        raise ConfigurationError("metrics_table: expected at least one (label, Metrics) pair, received none.")
    labels = [str(lbl) for lbl, _ in runs]
    if len(set(labels)) != len(labels):
        raise ConfigurationError(f"metrics_table: labels must be unique, received {labels}.")
    for lbl, m in runs:
        if not isinstance(m, Metrics):
            raise ConfigurationError(f"metrics_table: run {lbl!r} is a {type(m).__name__}, expected Metrics.")
    if relative_to is not None and relative_to not in labels:
        raise UnknownOptionError("run label", relative_to, labels)
    order: list[tuple[str, str]] = []
    values: dict[tuple[str, str], dict[str, float | None]] = {}
    for lbl, m in runs:
        for name, unit, v in m.rows():
            key = (name, unit)
            if key not in values:
                order.append(key)
                values[key] = {}
            values[key][lbl] = v
    header = ["metric", "unit", *labels]
    body = []
    for key in order:
        row = [key[0], key[1]]
        ref = values[key].get(relative_to) if relative_to is not None else None
        for lbl in labels:
            v = values[key].get(lbl)
            cell = _fmt(v)
            if ref is not None and v is not None and lbl != relative_to and ref != 0:
                cell += f" ({100.0 * (v / ref - 1.0):+.1f}%)"
            row.append(cell)
        body.append(row)
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        left = [r[i].ljust(widths[i]) for i in range(2)]
        right = [r[i].rjust(widths[i]) for i in range(2, len(r))]
        return "  ".join(left + right).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(r) for r in body)])


def _window_start(result: Any, skip: float) -> int:
    skip = float(skip)
    n = int(result.u.shape[0])
    if n == 0:
        raise DimensionError("compute_metrics: the result has no steps (N = 0); simulate for at least one step.")
    t = np.asarray(result.t, dtype=float)
    if not (math.isfinite(skip) and skip >= 0.0) or skip >= t[n - 1] - t[0] + 1e-12 * max(1.0, abs(t[n - 1])):
        raise ConfigurationError(
            f"compute_metrics: skip must be in [0, {t[n - 1] - t[0]:.6g}) s (the simulated span), received {skip}."
        )
    return int(np.searchsorted(t[:n], t[0] + skip - 1e-9 * max(1.0, result.Ts)))


def _stats(name: str, unit: str, s: np.ndarray) -> SignalStats:
    if s.size == 0:
        return SignalStats(name, unit, 0.0, 0.0)
    if not np.all(np.isfinite(s)):
        raise ConfigurationError(
            f"compute_metrics: {name!r} has non-finite samples; the run diverged or the log is corrupt."
        )
    return SignalStats(name, unit, float(np.max(np.abs(s))), float(np.sqrt(np.mean(s**2))))


def compute_metrics(
    result: Any,
    *,
    comfort_quantity: str | None = DEFAULT_COMFORT_QUANTITY,
    skip: float = 0.0,
) -> Metrics:
    """Peak/RMS of every quantity and input, ISO 2631 comfort and actuator energy of one run.

    Parameters
    ----------
    result : SimulationResult
        The run.
    comfort_quantity : str or None
        Quantity whose W_k-weighted RMS is the comfort figure (an acceleration [m/s^2]). With the
        default name the figure is None when the system has no such quantity; any other name must
        exist. None skips the comfort figure.
    skip : float
        Leave out the first ``skip`` seconds [s] (start-up transient) from every metric.

    Returns
    -------
    Metrics

    Raises
    ------
    UnknownOptionError
        ``comfort_quantity`` (other than the default) is not one of the result's quantities.
    ConfigurationError
        ``skip`` outside the run, non-finite samples, or a sample time too long for W_k.
    """
    k0 = _window_start(result, skip)
    n = int(result.u.shape[0])
    names = tuple(result.quantity_names)
    units = tuple(result.quantity_units)
    q = np.asarray(result.q, dtype=float)
    u = np.asarray(result.u, dtype=float)
    quantities = tuple(_stats(nm, un, q[k0:n, i]) for i, (nm, un) in enumerate(zip(names, units, strict=True)))
    units = list(result.metadata.get("input_units", ())) or [""] * len(result.input_names)
    inputs = tuple(_stats(nm, units[i], u[k0:n, i]) for i, nm in enumerate(result.input_names))
    aliases = tuple(input_aliases(result))

    comfort_name: str | None = None
    comfort: float | None = None
    if comfort_quantity is not None:
        if comfort_quantity in names:
            comfort_name = comfort_quantity
            fs = 1.0 / float(result.Ts)
            comfort = weighted_rms(q[:n, names.index(comfort_quantity)], fs, skip=k0 / fs)
        elif comfort_quantity != DEFAULT_COMFORT_QUANTITY:
            raise UnknownOptionError("comfort quantity", comfort_quantity, names,
                                     "Pass comfort_quantity=None to skip the comfort figure.")

    e_abs: float | None = None
    e_pos: float | None = None
    if POWER_QUANTITY in names:
        p = q[k0:n, names.index(POWER_QUANTITY)]
        e_abs = float(np.sum(np.abs(p)) * result.Ts)
        e_pos = float(np.sum(np.maximum(p, 0.0)) * result.Ts)

    t = np.asarray(result.t, dtype=float)
    return Metrics(
        system_name=str(result.system_name),
        controller_name=str(result.controller_name),
        window=(float(t[k0]), float(t[n])),
        quantities=quantities,
        inputs=inputs,
        comfort_quantity=comfort_name,
        comfort_wk_rms=comfort,
        actuator_energy=e_abs,
        actuator_positive_energy=e_pos,
        input_aliases=aliases,
    )


def input_aliases(result: Any) -> dict[str, str]:
    """``{input: quantity}`` for the inputs whose log equals a quantity's of the same unit (one signal
    under two names, e.g. a motor voltage ``V`` and its quantity ``voltage``): listed and drawn once."""
    n = int(result.u.shape[0])
    u = np.asarray(result.u, dtype=float)
    q = np.asarray(result.q, dtype=float)
    u_units = list(result.metadata.get("input_units", ())) or [""] * len(result.input_names)
    out: dict[str, str] = {}
    for i, name in enumerate(result.input_names):
        for j, qname in enumerate(result.quantity_names):
            if n and result.quantity_units[j] == u_units[i] and np.array_equal(u[:n, i], q[:n, j]):
                out[name] = qname
                break
    return out


def _weight_matrix(W: Any, names: Sequence[str], what: str) -> np.ndarray:
    n = len(names)
    if isinstance(W, Mapping):
        unknown = [k for k in W if k not in names]
        if unknown:
            raise UnknownOptionError(f"{what} weight name", unknown[0], names)
        return np.diag([float(W.get(k, 0.0)) for k in names])
    arr = np.asarray(W, dtype=float)
    if arr.ndim == 0:
        return float(arr) * np.eye(n)
    if arr.shape == (n,):
        return np.diag(arr)
    if arr.shape == (n, n):
        return arr
    raise DimensionError(
        f"closed_loop_cost: {what} must be a scalar, a ({n},) diagonal, an ({n}, {n}) matrix or a mapping "
        f"name -> weight for {list(names)}; received shape {arr.shape}."
    )


def closed_loop_cost(
    result: Any,
    Q: Any,
    R: Any,
    *,
    v: np.ndarray | None = None,
    quantity_weights: Mapping[str, float] | None = None,
    reference: Any = None,
    maps: Any = None,
) -> float:
    """The closed-loop cost ``J = sum_{k=0}^{N-1} x_k' Q x_k + v_k' R v_k + q_k' W q_k`` of a run.

    With a ``reference`` (and the ``maps`` it binds to) J weighs the error to it,
    ``(x_k - x_ref,k)' Q (x_k - x_ref,k) + (v_k - v_ref,k)' R (v_k - v_ref,k) + q_k' W q_k``, as
    the controllers' cost does (:func:`flatmpc.metrics.tracking_cost`).

    Parameters
    ----------
    result : SimulationResult
        The run; x_k = ``result.x[k]`` (k < N), v_k = ``result.v[k]`` and q_k = ``result.q[k]``
        (the quantities the simulator logs at (x_k, u_k, d_k)).
    Q : array_like or mapping
        State weight: (nx, nx) matrix, (nx,) diagonal, scalar, or mapping state name -> weight
        (as in :class:`~flatmpc.scenario.CostWeights`; unnamed states get 0) [1/unit^2].
    R : array_like or mapping
        Weight on v: (nu, nu), (nu,), scalar or mapping input name -> weight [1/unit(v)^2].
    v : array_like, shape (N, nu), optional
        Auxiliary input to use instead of ``result.v`` (required when the controller has none,
        e.g. v computed from u through the flatness maps for a baseline).
    quantity_weights : mapping of quantity name to weight, optional
        Diagonal weights W on the logged quantities [1/unit(q)^2] (``CostWeights.quantities``);
        None or empty adds nothing.
    reference : Reference, optional
        What the run tracked (a Setpoint, a FlatTrajectory); None: regulation to the origin.
    maps : FlatnessMaps, optional
        The simulated system's maps (required with ``reference``).

    Returns
    -------
    float
        J (dimensionless with Bryson-style weights).

    Raises
    ------
    ConfigurationError
        The result has no v and none was given, or a weight is negative or not finite.
    DimensionError
        Q, R or v has the wrong shape.
    UnknownOptionError
        A weighted quantity is not one of ``result.quantity_names``.
    """
    if reference is not None:
        if maps is None:
            raise ConfigurationError(
                "closed_loop_cost: a reference needs the flatness maps it binds to; pass maps=experiment.maps."
            )
        from flatmpc.metrics.tracking import tracking_cost

        return tracking_cost(result, reference, maps, Q, R, v=v, quantity_weights=quantity_weights)
    x = np.asarray(result.x, dtype=float)
    n = int(result.u.shape[0])
    nu = int(result.u.shape[1])
    if v is None:
        if result.v is None:
            raise ConfigurationError(
                f"closed_loop_cost: the result of controller {result.controller_name!r} has no auxiliary input v; "
                "pass v=... (shape (N, nu)) or compare flat controllers only."
            )
        vv = np.asarray(result.v, dtype=float)
    else:
        vv = np.asarray(v, dtype=float)
    if vv.shape != (n, nu):
        raise DimensionError(f"closed_loop_cost: v must have shape ({n}, {nu}), received {vv.shape}.")
    Qm = _weight_matrix(Q, tuple(result.state_names), "Q")
    Rm = _weight_matrix(R, tuple(result.input_names), "R")
    xs = x[:n]
    J = np.einsum("ki,ij,kj->", xs, Qm, xs) + np.einsum("ki,ij,kj->", vv, Rm, vv)
    if quantity_weights:
        names = tuple(result.quantity_names)
        idx, w = [], []
        for k, val in quantity_weights.items():
            if k not in names:
                raise UnknownOptionError("quantity in closed_loop_cost quantity_weights", k, names)
            if not (isinstance(val, (int, float, np.floating, np.integer)) and math.isfinite(val) and val >= 0):
                raise ConfigurationError(
                    f"closed_loop_cost: the weight of quantity {k!r} must be finite and >= 0, received {val!r}."
                )
            idx.append(names.index(k))
            w.append(float(val))
        q = np.asarray(result.q, dtype=float)[:n, idx]
        J = J + float(np.sum(q**2 @ np.asarray(w)))
    if not math.isfinite(J):
        raise ConfigurationError("closed_loop_cost: J is not finite; the run diverged or the weights are not finite.")
    return float(J)

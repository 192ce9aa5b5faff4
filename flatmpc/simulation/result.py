"""The log of one closed-loop simulation.

Call contract (N control steps, sample time Ts)
-----------------------------------------------
==============  ==============  ============================================================
field           shape           meaning
==============  ==============  ============================================================
t               (N+1,)          sample times t_k = k*Ts [s]
x               (N+1, nx)       plant state at the samples
u               (N, nu)         input held over [t_k, t_k+1)
v               (N, nu) | None  auxiliary input of flat controllers (None otherwise)
d               (N+1, 3, nd)    disturbance and its 1st and 2nd time derivatives at t_k
q               (N, nq)         performance quantities (FlatSystem.quantities) at
                                (x_k, u_k, d_k), one column per ``quantity_names``
step_time       (N,)            controller compute time of each step [s], measured by the
                                simulator around ``controller.step``
status          (N,)            :class:`~flatmpc.controllers.base.StepStatus` codes (int8)
estimate        EstimateLog     with an estimator (:mod:`flatmpc.estimation`): what it gave the
                | None          controller at each step and its covariance (:class:`EstimateLog`)
==============  ==============  ============================================================

Files
-----
``save(path)`` chooses the format by suffix:

``.npz``
    every array under its field name plus a JSON string ``meta`` (names, Ts, events,
    metadata); :meth:`SimulationResult.load` restores the result exactly.
``.csv``
    one row per sample t_k (N + 1 rows) with named columns ``t``, the state names, the input
    names, ``v_<input>`` (when there is a v), the disturbance names with ``_d1`` / ``_d2`` for
    the derivatives, the quantity names, ``step_time`` [s] and ``status``; the per-step columns
    are empty in the last row (there is no step after t_N). Values are written with 17
    significant digits, so a round trip is exact. Events, names and metadata go to the JSON
    sidecar ``path.with_suffix(".json")``, which :meth:`SimulationResult.load` needs. With an
    estimate, the columns ``<entry>_hat`` and ``<entry>_std`` (every entry of the augmented
    estimate), ``<sensor>_meas`` and ``estimator_step_time`` follow ``status`` (per step, empty in
    the last row); a CSV keeps only the covariance's diagonal (the ``.npz`` the whole of it).

Metadata values JSON cannot hold are stored as their ``repr`` string; non-finite floats in the
metadata as ``null``. Every file is written to a temporary file and renamed into place (a
failure leaves the old file or none), and data holding a non-finite value are refused
(:class:`~flatmpc.errors.FileError`), so no result file holds nan or inf. A damaged or
truncated file raises :class:`~flatmpc.errors.FileError` on load.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from flatmpc.controllers.base import ControllerEvent
from flatmpc.errors import (
    ConfigurationError,
    DimensionError,
    FileError,
    FlatMPCError,
    MissingFileError,
    UnknownOptionError,
)
from flatmpc.simulation.csv_table import read_numeric_csv
from flatmpc.simulation.estimate_log import EstimateLog, name_index
from flatmpc.simulation.files import atomic_write, atomic_write_text, check_output_file, finite_json

__all__ = ["EstimateLog", "SimulationResult"]


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Time series and events of one closed-loop run (see the module docstring for shapes)."""

    system_name: str
    controller_name: str
    Ts: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray | None
    d: np.ndarray
    q: np.ndarray
    step_time: np.ndarray
    status: np.ndarray
    events: tuple[ControllerEvent, ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    quantity_names: tuple[str, ...]
    quantity_units: tuple[str, ...]
    p: np.ndarray
    metadata: Mapping[str, Any] = field(default_factory=dict)
    estimate: EstimateLog | None = None

    def __post_init__(self) -> None:
        n = int(np.shape(self.u)[0]) if np.ndim(self.u) == 2 else -1
        nx, nu, nd, nq = len(self.state_names), len(self.input_names), len(self.disturbance_names), len(
            self.quantity_names
        )
        expected: dict[str, tuple[int, ...]] = {
            "t": (n + 1,),
            "x": (n + 1, nx),
            "u": (n, nu),
            "d": (n + 1, 3, nd),
            "q": (n, nq),
            "step_time": (n,),
            "status": (n,),
        }
        if self.v is not None:
            expected["v"] = (n, nu)
        for name, shape in expected.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape:
                raise DimensionError(
                    f"SimulationResult.{name}: expected an array of shape {shape} (N = {n} steps, nx = {nx}, "
                    f"nu = {nu}, nd = {nd}, nq = {nq}), received {np.shape(arr)}."
                )
        if len(self.quantity_units) != nq:
            raise DimensionError(
                f"SimulationResult.quantity_units: expected {nq} units, received {len(self.quantity_units)}."
            )
        if not (self.Ts > 0 and math.isfinite(self.Ts)):
            raise ConfigurationError(f"SimulationResult.Ts must be > 0 [s], received {self.Ts}.")
        object.__setattr__(self, "events", tuple(self.events))
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))
        if self.estimate is not None:
            if not isinstance(self.estimate, EstimateLog):
                raise ConfigurationError(f"SimulationResult.estimate: expected an EstimateLog or None, received "
                                         f"{type(self.estimate).__name__}.")
            if self.estimate.s.shape[0] != n:
                raise DimensionError(f"SimulationResult.estimate: expected {n} steps, received "
                                     f"{self.estimate.s.shape[0]}.")

    # ------------------------------------------------------------------ access
    @property
    def n_steps(self) -> int:
        """Number of control steps N."""
        return int(self.u.shape[0])

    @property
    def duration(self) -> float:
        """Simulated time t_N - t_0 [s]."""
        return float(self.t[-1] - self.t[0])

    def state(self, name: str) -> np.ndarray:
        """Time series of the state ``name``, shape (N+1,), in its unit.

        Raises
        ------
        UnknownOptionError
            No state of that name (the message lists them).
        """
        return self.x[:, name_index("state", name, self.state_names)]

    def input(self, name: str) -> np.ndarray:
        """Time series of the input ``name``, shape (N,)."""
        return self.u[:, name_index("input", name, self.input_names)]

    def quantity(self, name: str) -> np.ndarray:
        """Time series of the performance quantity ``name``, shape (N,)."""
        return self.q[:, name_index("quantity", name, self.quantity_names)]

    def disturbance(self, name: str, order: int = 0) -> np.ndarray:
        """The disturbance ``name`` (order 0) or its ``order``-th derivative, shape (N+1,)."""
        if order not in (0, 1, 2):
            raise ConfigurationError(f"SimulationResult.disturbance: order must be 0, 1 or 2, received {order}.")
        return self.d[:, order, name_index("disturbance", name, self.disturbance_names)]

    def truncated(self, n_steps: int) -> SimulationResult:
        """The first ``n_steps`` steps (samples 0 .. n_steps) of this result; events up to then."""
        if not 0 <= n_steps <= self.n_steps:
            raise ConfigurationError(
                f"SimulationResult.truncated: n_steps must be in [0, {self.n_steps}], received {n_steps}."
            )
        k = n_steps
        return replace(
            self,
            t=self.t[: k + 1].copy(),
            x=self.x[: k + 1].copy(),
            u=self.u[:k].copy(),
            v=None if self.v is None else self.v[:k].copy(),
            d=self.d[: k + 1].copy(),
            q=self.q[:k].copy(),
            step_time=self.step_time[:k].copy(),
            status=self.status[:k].copy(),
            events=tuple(e for e in self.events if e.step <= k),
            estimate=None if self.estimate is None else self.estimate.truncated(k),
        )

    # ------------------------------------------------------------------ files
    def _meta(self) -> dict[str, Any]:
        return {
            "format": "flatmpc.SimulationResult",
            "version": 1,
            "system_name": self.system_name,
            "controller_name": self.controller_name,
            "Ts": self.Ts,
            "n_steps": self.n_steps,
            "has_v": self.v is not None,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "disturbance_names": list(self.disturbance_names),
            "quantity_names": list(self.quantity_names),
            "quantity_units": list(self.quantity_units),
            "p": self.p.tolist(),
            "events": [{"step": e.step, "time": e.time, "kind": e.kind, "message": e.message} for e in self.events],
            "metadata": dict(self.metadata),
            "csv_columns": self._csv_columns(),
            "estimate": None if self.estimate is None else self.estimate._meta(),
        }

    def _csv_columns(self) -> list[str]:
        cols = ["t", *self.state_names, *self.input_names]
        if self.v is not None:
            cols += [f"v_{n}" for n in self.input_names]
        for j in range(3):
            cols += [n if j == 0 else f"{n}_d{j}" for n in self.disturbance_names]
        cols += [*self.quantity_names, "step_time", "status"]
        if self.estimate is not None:
            cols += self.estimate._csv_columns()
        return cols

    def save(self, path: str | Path) -> Path:
        """Write the result to ``path`` (``.npz`` or ``.csv``, see the module docstring).

        Each file is written to a temporary file and renamed into place, so a failure (a full
        disk, an interrupt) leaves the old file or none, never a partial one. Non-finite data are
        refused before anything is written.

        Returns
        -------
        pathlib.Path
            The file written (the CSV's JSON sidecar is ``path.with_suffix(".json")``).

        Raises
        ------
        UnknownOptionError
            The suffix is neither ``.npz`` nor ``.csv``.
        FileError
            The data hold a non-finite value (the message names the field and the step), or the
            file cannot be written (not writable, disk full); nothing is written.
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".npz", ".csv"):
            raise UnknownOptionError("result file suffix", suffix or "(none)", (".npz", ".csv"))
        self._check_finite(path)
        meta = json.dumps(finite_json(self._meta()), default=_json_default, indent=1, allow_nan=False)
        if suffix == ".npz":
            arrays: dict[str, np.ndarray] = {
                "t": self.t, "x": self.x, "u": self.u, "d": self.d, "q": self.q,
                "step_time": self.step_time, "status": self.status, "p": self.p,
            }
            if self.v is not None:
                arrays["v"] = self.v
            if self.estimate is not None:
                e = self.estimate
                arrays.update({"est_s": e.s, "est_P": e.P, "est_y": e.y, "est_measured": e.measured,
                               "est_innovation": e.innovation, "est_step_time": e.step_time})
            return atomic_write(path, lambda fh: np.savez(fh, meta=np.array(meta), **arrays))
        cols = self._csv_columns()
        if len(set(cols)) != len(cols):
            dup = sorted({c for c in cols if cols.count(c) > 1})
            raise ConfigurationError(
                f"SimulationResult.save: CSV column names clash ({', '.join(dup)}); save as .npz instead."
            )
        text = self._csv_text(cols)
        side = path.with_suffix(".json")
        check_output_file(side, "CSV sidecar")
        atomic_write_text(path, text)
        atomic_write_text(side, meta)
        return path

    def _check_finite(self, path: Path) -> None:
        """FileError naming the first non-finite entry of the data (nothing is written)."""
        fields = ["t", "x", "u", "d", "q", "step_time", "p"] + (["v"] if self.v is not None else [])
        if self.estimate is not None:
            fields += ["estimate.s", "estimate.P", "estimate.y", "estimate.innovation", "estimate.step_time"]
        for name in fields:
            obj: Any = self
            for part in name.split("."):
                obj = getattr(obj, part)
            a = np.asarray(obj, dtype=float)
            if a.size and not np.isfinite(a).all():
                idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
                raise FileError(
                    f"SimulationResult.save({str(path)!r}): field {name} holds a non-finite value "
                    f"({a[idx]}) at index {idx}; result files hold finite values only, nothing was written. "
                    "Save result.truncated(k) with k before the first non-finite step, or find where it came from "
                    "(a diverging plant, a road returning nan)."
                )

    def _csv_text(self, cols: list[str]) -> str:
        """The CSV text: the header and N + 1 rows; the per-step columns are empty in the last row."""
        n, nq = self.n_steps, len(self.quantity_names)
        t2, d2 = self.t.reshape(n + 1, 1), self.d.reshape(n + 1, -1)
        step = [self.u] + ([self.v] if self.v is not None else [])
        tail = [self.q.reshape(n, nq), self.step_time.reshape(n, 1)]
        status = self.status.tolist()
        e = self.estimate
        est = [] if e is None else [e.s, e.std, e.y, e.step_time.reshape(n, 1)]
        n_est = sum(a.shape[1] for a in est)
        fmt = "%.17g"
        lines = [",".join(cols)]
        for k in range(n + 1):
            parts = [fmt % v for a in (t2, self.x) for v in a[k]]
            parts += [""] * sum(a.shape[1] for a in step) if k == n else [fmt % v for a in step for v in a[k]]
            parts += [fmt % v for v in d2[k]]
            parts += [""] * (nq + 2) if k == n else [*(fmt % v for a in tail for v in a[k]), str(int(status[k]))]
            if est:
                parts += [""] * n_est if k == n else [fmt % v for a in est for v in a[k]]
            lines.append(",".join(parts))
        return "\n".join(lines) + "\n"

    @classmethod
    def load(cls, path: str | Path) -> SimulationResult:
        """Read a result written by :meth:`save` (``.npz``, or ``.csv`` with its JSON sidecar).

        Raises
        ------
        UnknownOptionError
            The suffix is neither ``.npz`` nor ``.csv``.
        ConfigurationError
            The file is not a flatmpc result (or the CSV's sidecar is missing or does not match).
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".npz":
            try:
                with np.load(path, allow_pickle=False) as f:
                    if "meta" not in f.files:
                        raise ConfigurationError(f"{path}: not a flatmpc SimulationResult (no 'meta' entry).")
                    meta = _read_meta(str(f["meta"]), path)
                    arr = {k: f[k] for k in f.files if k != "meta"}
                est = None
                if meta.get("estimate"):
                    em = meta["estimate"]
                    est = EstimateLog(em["kind"], tuple(em["names"]), arr["est_s"], arr["est_P"],
                                      tuple(em["sensor_names"]), arr["est_y"], arr["est_measured"].astype(bool),
                                      arr["est_innovation"], arr["est_step_time"])
                return cls._from(meta, arr["t"], arr["x"], arr["u"], arr.get("v"), arr["d"], arr["q"],
                                 arr["step_time"], arr["status"].astype(np.int8), est)
            except FlatMPCError:
                raise
            except FileNotFoundError as exc:
                raise MissingFileError(f"{path}: no such result file; give the path of a saved .npz.") from exc
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
                raise FileError(
                    f"{path}: not a readable flatmpc result ({type(exc).__name__}: {exc}); the file is damaged or "
                    "truncated. Write it again with SimulationResult.save."
                ) from exc
        if suffix == ".csv":
            side = path.with_suffix(".json")
            if not side.is_file():
                raise ConfigurationError(
                    f"{path}: the JSON sidecar {side.name} with names and events is missing; keep it next to "
                    "the CSV (save() writes both)."
                )
            meta = _read_meta(side.read_text(), side)
            with open(path) as fh:
                header = fh.readline().strip().split(",")
            if header != meta["csv_columns"]:
                raise ConfigurationError(
                    f"{path}: the CSV columns do not match its sidecar {side.name}; expected "
                    f"{meta['csv_columns']}, received {header}."
                )
            cols = meta["csv_columns"]
            nx, nu = len(meta["state_names"]), len(meta["input_names"])
            nq = len(meta["quantity_names"])
            em = meta.get("estimate")
            n_est = 2 * len(em["names"]) + len(em["sensor_names"]) + 1 if em else 0
            per_step = cols[1 + nx: 1 + nx + nu * (2 if meta["has_v"] else 1)] + cols[len(cols) - nq - 2 - n_est:]
            table = read_numeric_csv(path, cols, per_step)
            nd = len(meta["disturbance_names"])
            if table.shape[0] == 0:
                raise FileError(f"{path}: no data row below the header; the file is damaged or truncated. Write it "
                                "again with SimulationResult.save.")
            n = table.shape[0] - 1
            c = 0

            def take(width: int) -> np.ndarray:
                nonlocal c
                out = table[:, c: c + width]
                c += width
                return out

            t = take(1)[:, 0].copy()
            x = take(nx).copy()
            u = take(nu)[:n].copy()
            v = take(nu)[:n].copy() if meta["has_v"] else None
            d = take(3 * nd).reshape(n + 1, 3, nd).copy()
            q = take(nq)[:n].copy()
            step_time = take(1)[:n, 0].copy()
            status = take(1)[:n, 0].astype(np.int8)
            est = None
            if em:
                ns, ny = len(em["names"]), len(em["sensor_names"])
                es, sd, ey = take(ns)[:n].copy(), take(ns)[:n], take(ny)[:n].copy()
                P = np.zeros((n, ns, ns))
                P[:, np.arange(ns), np.arange(ns)] = sd**2
                est = EstimateLog(em["kind"], tuple(em["names"]), es, P, tuple(em["sensor_names"]), ey,
                                  np.ones(n, dtype=bool), np.zeros((n, ny)), take(1)[:n, 0].copy())
            return cls._from(meta, t, x, u, v, d, q, step_time, status, est)
        raise UnknownOptionError("result file suffix", suffix or "(none)", (".npz", ".csv"))

    @classmethod
    def _from(cls, meta: dict[str, Any], t: np.ndarray, x: np.ndarray, u: np.ndarray, v: np.ndarray | None,
              d: np.ndarray, q: np.ndarray, step_time: np.ndarray, status: np.ndarray,
              estimate: EstimateLog | None = None) -> SimulationResult:
        return cls(
            system_name=meta["system_name"],
            controller_name=meta["controller_name"],
            Ts=float(meta["Ts"]),
            t=t, x=x, u=u, v=v, d=d, q=q, step_time=step_time, status=status,
            events=tuple(ControllerEvent(int(e["step"]), float(e["time"]), e["kind"], e["message"])
                         for e in meta["events"]),
            state_names=tuple(meta["state_names"]),
            input_names=tuple(meta["input_names"]),
            disturbance_names=tuple(meta["disturbance_names"]),
            quantity_names=tuple(meta["quantity_names"]),
            quantity_units=tuple(meta["quantity_units"]),
            p=np.asarray(meta["p"], dtype=float),
            metadata=meta["metadata"],
            estimate=estimate,
        )

    def __repr__(self) -> str:
        return (
            f"SimulationResult({self.system_name!r}, controller={self.controller_name!r}, N={self.n_steps}, "
            f"Ts={self.Ts}, events={len(self.events)})"
        )


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (Mapping, MappingProxyType)):
        return dict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=repr)
    return repr(obj)


def _read_meta(text: str, where: Path) -> dict[str, Any]:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigurationError(f"{where}: metadata is not valid JSON ({exc}).") from None
    if not isinstance(meta, dict) or meta.get("format") != "flatmpc.SimulationResult":
        raise ConfigurationError(f"{where}: not a flatmpc SimulationResult file.")
    return meta

"""The derived flatness maps of a :class:`~flatmpc.system.FlatSystem` (the result of derivation).

Call contract
-------------
=======  ===============  ==================================================================
symbol   shape            meaning
=======  ===============  ==================================================================
z        (nz,) nz == nx   Brunovsky coordinates: for each output i, y_i, y_i', ...,
                          y_i^(r_i - 1), outputs stacked in order
v        (nu,)            auxiliary input, v_i = y_i^(r_i)
dbar     (n_dbar,)        disturbance and its time derivatives, derivative-major:
                          [d, d', d'', ..., d^(m)], n_dbar = nd * (m + 1); names in
                          :attr:`FlatnessMaps.dbar_names` (e.g. ``zr, zr_d1, zr_d2``)
p        (np,)            parameters (:attr:`FlatSystem.p_default`)
=======  ===============  ==================================================================

Every map takes the same full ``dbar`` (entries a map does not use are ignored), so a caller
builds one ``dbar`` per time instant: from d and its derivatives as an array of shape
(n_dbar_orders, nd) flattened row-major (:meth:`FlatnessMaps.stack_dbar`); for a batch of nt
instants, ``values.reshape(nt, -1)`` of shape (nt, n_dbar_orders, nd). Without disturbances
(nd == 0), ``n_dbar_orders == 0`` and dbar is empty.

CasADi Functions (named inputs and outputs)::

    to_flat(x, dbar, p) -> z
    from_flat(z, dbar, p) -> x
    input_map(x, v, dbar, p) -> u          # alpha: the u that makes y^(r) = v
    flat_input(x, u, dbar, p) -> v         # y^(r) along the dynamics
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, FlatnessDomainError, SolverError
from flatmpc.flatness.verification import Verification
from flatmpc.system import FlatSystem

__all__ = ["FlatnessMaps", "MapKind", "Verification", "check_maps_match"]

MapKind = Literal["linear", "affine", "nonlinear"]
"""How a map is inverted.

``"linear"``: linear in the knowns with constant (parameter-only) matrices, exposed as numpy
arrays (state map: exactly ``x = S(p) z + Dr(p) dbar + x0(p)``, x0 a constant offset, zero
unless the dynamics have a constant term such as an ambient temperature's heat flow);
``"affine"``: affine in the unknown with coefficients depending on x or dbar, solved exactly;
``"nonlinear"``: solved by a CasADi Newton rootfinder (``RuntimeError`` from CasADi when Newton
does not converge; :meth:`FlatnessMaps.linearize_state_map` turns it into ``SolverError``).
"""


@dataclass(frozen=True, eq=False)
class FlatnessMaps:
    """Flatness maps of a system through its flat output, with the Brunovsky chain.

    Built by :func:`flatmpc.flatness.derive_flatness`; ``print(maps)`` shows :meth:`summary`.

    Attributes
    ----------
    system : FlatSystem
        The system the maps were derived from.
    relative_degrees : tuple of int
        r_i for each output; sum == nx.
    n_dbar_orders : int
        m + 1: how many derivative orders of d (0..m) are stacked in dbar, i.e. exactly the
        number of orders a simulator must supply (road values of shape (n_dbar_orders, nd) per
        instant, flattened row-major into dbar). 0 when the system has no disturbance (nd == 0),
        so ``n_dbar == nd * n_dbar_orders`` always holds.
    dbar_names : tuple of str
        Names of the dbar entries, derivative-major (``zr, zr_d1, zr_d2``).
    z_names : tuple of str
        Names of the flat coordinates (``L, L_d1, L_d2, L_d3``).
    v_names : tuple of str
        Names of the auxiliary inputs (``L_d4``).
    dbar : casadi.SX
        The dbar symbols, shape (n_dbar, 1).
    z_expr : casadi.SX
        Flat coordinates as expressions of (system.x, dbar, system.p), shape (nx, 1).
    v_expr : casadi.SX
        y^(r) as expressions of (system.x, system.u, dbar, system.p), shape (nu, 1).
    to_flat, from_flat, input_map, flat_input : casadi.Function
        The four maps (see the module docstring for their signatures).
    state_map_kind, input_map_kind : MapKind
        How ``from_flat`` and ``input_map`` invert their forward maps.
    A, B : numpy.ndarray
        Continuous Brunovsky pair, shapes (nx, nx) and (nx, nu): z' = A z + B v.
    verification : Verification
        Sample-based checks made at derivation.
    decoupling : casadi.Function or None
        ``decoupling(x, u, dbar, p) -> Bdec``, the decoupling matrix dv/du, shape (nu, nu).
    linear_state_map : casadi.Function or None
        ``linear_state_map(p) -> (S, Dr, x0)`` when ``state_map_kind == "linear"`` (``x0`` may be
        absent from a hand-built Function: zero), else None.
    from_flat_linearization : casadi.Function or None
        ``from_flat_linearization(z, dbar, p) -> (x, S, Dr)``: from_flat and its Jacobians
        with respect to z and dbar (any kind; implicit-function derivatives for the rootfinder).
    state_map_note, input_map_note : str
        One sentence on how each inverse is computed (shown in the summary).
    state_map_explicit, input_map_explicit : bool
        Whether ``from_flat`` / ``input_map`` is one SX expression (no rootfinder inside): it then
        accepts CasADi symbols, expands and generates to C with the rest.
    cancellations : tuple of (str, int, tuple of str)
        Where terms cancel algebraically in the outputs' derivatives (output, order, the states and
        inputs whose coefficients vanish): found by value on the box, the chain continuing with the
        expression free of them.
    derivation_seconds : float
        Wall time of the derivation [s] (symbolic work, Function construction, verification).
    """

    system: FlatSystem
    relative_degrees: tuple[int, ...]
    n_dbar_orders: int
    dbar_names: tuple[str, ...]
    z_names: tuple[str, ...]
    v_names: tuple[str, ...]
    dbar: ca.SX
    z_expr: ca.SX
    v_expr: ca.SX
    to_flat: ca.Function
    from_flat: ca.Function
    input_map: ca.Function
    flat_input: ca.Function
    state_map_kind: MapKind
    input_map_kind: MapKind
    A: np.ndarray
    B: np.ndarray
    verification: Verification
    decoupling: ca.Function | None = None
    linear_state_map: ca.Function | None = None
    from_flat_linearization: ca.Function | None = None
    state_map_note: str = ""
    input_map_note: str = ""
    derivation_seconds: float = float("nan")
    state_map_explicit: bool = True
    input_map_explicit: bool = True
    cancellations: tuple[tuple[str, int, tuple[str, ...]], ...] = ()

    @property
    def n_dbar(self) -> int:
        """Length of dbar."""
        return len(self.dbar_names)

    @property
    def nz(self) -> int:
        """Number of flat coordinates (== nx)."""
        return len(self.z_names)

    def _p(self, p: np.ndarray | None) -> np.ndarray:
        if p is None:
            return self.system.p_default
        arr = np.asarray(p, dtype=float).reshape(-1)
        if arr.shape != (self.system.n_p,):
            raise DimensionError(
                f"parameters p: expected shape ({self.system.n_p},) ({', '.join(self.system.parameter_names)}), "
                f"received {np.shape(p)}. Pass system.p_default or system.params(...)."
            )
        return arr

    def _vector(self, value: np.ndarray, n: int, what: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float).reshape(-1)
        if arr.shape != (n,):
            raise DimensionError(f"{what}: expected shape ({n},), received {np.shape(value)}.")
        return arr

    def _finite(self, what: str, **values: np.ndarray) -> None:
        for name, arr in values.items():
            if not np.all(np.isfinite(arr)):
                raise ConfigurationError(f"{what}: expected finite {name}, received {arr.tolist()}.")

    def stack_dbar(self, d_orders: np.ndarray) -> np.ndarray:
        """dbar from the disturbance and its derivatives, one row per derivative order.

        Parameters
        ----------
        d_orders : numpy.ndarray, shape (n_dbar_orders, nd)
            Row j holds d^(j) for every channel (units of d per s^j).

        Returns
        -------
        numpy.ndarray, shape (n_dbar,)
            Derivative-major dbar (row-major flattening of ``d_orders``).
        """
        arr = np.asarray(d_orders, dtype=float)
        expected = (self.n_dbar_orders, self.system.nd)
        if arr.shape != expected:
            raise DimensionError(
                f"stack_dbar: expected d_orders of shape {expected} (derivative orders x disturbances), "
                f"received {arr.shape}. Row j must hold the j-th time derivative of every disturbance."
            )
        return arr.reshape(-1).copy()

    def state_map_matrices(self, p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """S and Dr of the linear state map ``x = S z + Dr dbar + x0`` at parameters p.

        Only for ``state_map_kind == "linear"`` (for the quarter car these are the paper's S and
        Dr, with Dr's columns ordered as dbar). The offset x0 is :meth:`state_map_offset` (zero
        for the quarter car).

        Parameters
        ----------
        p : numpy.ndarray, shape (np,), optional
            Parameters (default :attr:`FlatSystem.p_default`).

        Returns
        -------
        S : numpy.ndarray, shape (nx, nx)
        Dr : numpy.ndarray, shape (nx, n_dbar)

        Raises
        ------
        ConfigurationError
            The state map is not linear (use ``linearize_state_map``).
        DimensionError
            ``p`` has the wrong shape.
        """
        out = self._linear_state_map_at(p)
        return np.array(out["S"], dtype=float), np.array(out["Dr"], dtype=float).reshape(self.nz, self.n_dbar)

    def _linear_state_map_at(self, p: np.ndarray | None) -> dict:
        """``linear_state_map`` evaluated at p, or the ConfigurationError of a map that is not linear (the checks
        and messages of :meth:`state_map_matrices` and :meth:`state_map_offset`)."""
        if self.state_map_kind != "linear" or self.linear_state_map is None:
            why = {"affine": "its coefficients depend on dbar: " + self.state_map_note,
                   "nonlinear": "x depends nonlinearly on z"}.get(
                self.state_map_kind, "no linear_state_map Function is attached"
            )
            raise ConfigurationError(
                f"state_map_matrices: expected a linear state map, but the state map of {self.system.name!r} is "
                f"{self.state_map_kind} ({why}). Use linearize_state_map(z, dbar, p) for a local S and Dr."
            )
        return self.linear_state_map(p=self._p(p))

    def state_map_offset(self, p: np.ndarray | None = None) -> np.ndarray:
        """The constant offset x0 of the linear state map ``x = S z + Dr dbar + x0`` at parameters p.

        Zero unless the dynamics have a constant term at dbar = 0 (an ambient temperature's heat flow, a
        weight): then z = 0 is the state x0, not x = 0.

        Parameters
        ----------
        p : numpy.ndarray, shape (np,), optional
            Parameters (default :attr:`FlatSystem.p_default`).

        Returns
        -------
        x0 : numpy.ndarray, shape (nx,)
            [unit(x)]

        Raises
        ------
        ConfigurationError
            The state map is not linear (see :meth:`state_map_matrices`).
        DimensionError
            ``p`` has the wrong shape.
        """
        out = self._linear_state_map_at(p)
        if "x0" not in out:  # a hand-built Function without the offset
            return np.zeros(self.nz)
        return np.array(out["x0"], dtype=float).reshape(self.nz)

    def linearize_state_map(
        self, z: np.ndarray, dbar: np.ndarray, p: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linearization ``x ~ x0 + S (z - z0) + Dr (dbar - dbar0)`` at (z0, dbar0).

        Parameters
        ----------
        z : numpy.ndarray, shape (nx,)
            Flat coordinates z0 (units of the outputs and their derivatives).
        dbar : numpy.ndarray, shape (n_dbar,)
            Disturbance and derivatives dbar0.
        p : numpy.ndarray, shape (np,), optional
            Parameters (default :attr:`FlatSystem.p_default`).

        Returns
        -------
        x0 : numpy.ndarray, shape (nx,)
        S : numpy.ndarray, shape (nx, nx)
        Dr : numpy.ndarray, shape (nx, n_dbar)

        Raises
        ------
        DimensionError
            An argument has the wrong shape.
        SolverError
            The Newton inverse of a nonlinear state map did not converge at (z, dbar).
        """
        if self.from_flat_linearization is None:
            raise ConfigurationError("linearize_state_map: these maps carry no from_flat_linearization Function.")
        zv, dv = self._vector(z, self.nz, "z"), self._vector(dbar, self.n_dbar, "dbar")
        try:
            out = self.from_flat_linearization(z=zv, dbar=dv, p=self._p(p))
        except RuntimeError as exc:  # maps built elsewhere with a rootfinder that raises
            raise SolverError(
                f"linearize_state_map: from_flat did not converge at z = {zv.tolist()}, dbar = {dv.tolist()} "
                f"({self.state_map_note}). Expected z inside the region where the state map is invertible; check "
                "the point or linearize elsewhere."
            ) from exc
        x0 = np.array(out["x"], dtype=float).reshape(-1)
        if not np.all(np.isfinite(x0)):
            raise FlatnessDomainError(
                f"linearize_state_map: from_flat found no solution at z = {zv.tolist()}, dbar = {dv.tolist()} "
                f"({self.state_map_note}). Expected z inside the region where the state map is invertible; check "
                "the point or linearize elsewhere.",
                point=self._names_point(self.z_names + self.dbar_names, zv, dv),
                map_name="from_flat",
            )
        return (
            x0,
            np.array(out["S"], dtype=float).reshape(self.nz, self.nz),
            np.array(out["Dr"], dtype=float).reshape(self.nz, self.n_dbar),
        )

    def _names_point(self, names: tuple[str, ...], *values: np.ndarray) -> dict[str, float]:
        return {k: float(v) for k, v in zip(names, np.concatenate(values), strict=True)}

    def evaluate_state(self, z: np.ndarray, dbar: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
        """x = from_flat(z, dbar, p), checked: the state whose flat coordinates are z [state units].

        Parameters
        ----------
        z : numpy.ndarray, shape (nx,)
            Flat coordinates (units of the outputs and their derivatives).
        dbar : numpy.ndarray, shape (n_dbar,), optional
            Disturbance and its derivatives (default zeros).
        p : numpy.ndarray, shape (np,), optional
            Parameters (default :attr:`FlatSystem.p_default`).

        Returns
        -------
        numpy.ndarray, shape (nx,)

        Raises
        ------
        FlatnessDomainError
            No state has these flat coordinates on the branch the maps were verified on (the
            inverse found no solution); the error names the point.
        DimensionError
            An argument has the wrong shape.
        ConfigurationError
            An argument is not finite.
        """
        zv = self._vector(z, self.nz, "z")
        dv = np.zeros(self.n_dbar) if dbar is None else self._vector(dbar, self.n_dbar, "dbar")
        pv = self._p(p)
        self._finite("evaluate_state", z=zv, dbar=dv, p=pv)
        x = np.asarray(self.from_flat(zv, dv, pv), dtype=float).reshape(-1)
        if np.all(np.isfinite(x)):
            return x
        point = self._names_point(self.z_names + self.dbar_names, zv, dv)
        where = ", ".join(f"{k} = {v:.6g}" for k, v in point.items())
        raise FlatnessDomainError(
            f"from_flat: no state of {self.system.name!r} has the flat coordinates {where} on the verified branch "
            f"({self.state_map_note}). Expected flat coordinates inside the region the maps were verified on "
            f"(print(maps) shows the box); move the point (a reachable setpoint or plan) or widen the states' ranges "
            "and derive again.",
            point=point,
            map_name="from_flat",
        )

    def evaluate_input(
        self, x: np.ndarray, v: np.ndarray, dbar: np.ndarray | None = None, p: np.ndarray | None = None
    ) -> np.ndarray:
        """u = input_map(x, v, dbar, p), checked: the input that makes y^(r) = v [input units].

        Raises
        ------
        FlatnessDomainError
            No finite input gives v at x: the u it needs lies beyond the inverse's reach (2^7 x the
            inputs' range widths around them; the error gives that u), the decoupling matrix is
            singular there, or the inverse found no solution; the error names the point.
        DimensionError
            An argument has the wrong shape.
        ConfigurationError
            An argument is not finite.
        """
        xv = self._vector(x, self.system.nx, "x")
        vv = self._vector(v, self.system.nu, "v")
        dv = np.zeros(self.n_dbar) if dbar is None else self._vector(dbar, self.n_dbar, "dbar")
        pv = self._p(p)
        self._finite("evaluate_input", x=xv, v=vv, dbar=dv, p=pv)
        u = np.asarray(self.input_map(xv, vv, dv, pv), dtype=float).reshape(-1)
        if np.all(np.isfinite(u)):
            return u
        point = self._names_point(self.system.state_names + self.v_names + self.dbar_names, xv, vv, dv)
        where = ", ".join(f"{k} = {val:.6g}" for k, val in point.items())
        from flatmpc.flatness.no_input import no_input_reason

        why, what = no_input_reason(self, xv, vv, dv, pv)
        raise FlatnessDomainError(
            f"input_map: no finite input of {self.system.name!r} gives {where}: {why}. {what}",
            point=point,
            map_name="input_map",
        )

    def brunovsky_discrete(self, Ts: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretization (Ad, Bd) of (A, B) with sample time Ts [s].

        ``expm([[A, B], [0, 0]] * Ts) = [[Ad, Bd], [0, I]]``.

        Returns
        -------
        Ad : numpy.ndarray, shape (nx, nx)
        Bd : numpy.ndarray, shape (nx, nu)
        """
        from scipy.linalg import expm

        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigurationError(f"brunovsky_discrete: expected a sample time Ts > 0 [s], received {Ts}.")
        nx, nu = self.B.shape
        M = np.zeros((nx + nu, nx + nu))
        M[:nx, :nx] = self.A
        M[:nx, nx:] = self.B
        E = expm(M * float(Ts))
        return E[:nx, :nx].copy(), E[:nx, nx:].copy()

    def summary(self) -> str:
        """Readable summary: relative degrees, flat coordinates, state and input maps, checks."""
        from flatmpc.flatness.summary import render_summary

        return render_summary(self)

    def __str__(self) -> str:
        return self.summary()

    def __repr__(self) -> str:
        return (
            f"FlatnessMaps({self.system.name!r}, relative_degrees={self.relative_degrees}, "
            f"z={list(self.z_names)}, v={list(self.v_names)}, dbar={list(self.dbar_names)}, "
            f"state_map={self.state_map_kind}, input_map={self.input_map_kind}, "
            f"verified={self.verification.passed})"
        )


def check_maps_match(system: FlatSystem, maps: object, who: str) -> FlatnessMaps:
    """``maps`` after checking they were derived from ``system`` itself (its very symbols).

    The maps' expressions are in the symbols of the FlatSystem they were derived from; used with
    another system (another model, or the same model file built a second time, which creates new
    symbols) they leave free variables that CasADi reports only when a Function is built.

    Raises
    ------
    ConfigurationError
        ``maps`` is not a FlatnessMaps, or belongs to another system (the message says which and
        to derive the maps of the controlled system).
    """
    if not isinstance(maps, FlatnessMaps):
        raise ConfigurationError(
            f"{who}: expected FlatnessMaps (derive_flatness(system)), received {type(maps).__name__}."
        )
    ms = maps.system
    if ms is system:
        return maps
    if (ms.nx, ms.nu, ms.nd, ms.n_p) != (system.nx, system.nu, system.nd, system.n_p):
        raise ConfigurationError(
            f"{who}: the maps belong to {ms.name!r} (nx, nu, nd, np = {ms.nx}, {ms.nu}, {ms.nd}, {ms.n_p}), not to "
            f"{system.name!r} ({system.nx}, {system.nu}, {system.nd}, {system.n_p}). Derive the maps of the "
            "controlled system: derive_flatness(system)."
        )
    for kind, a, b in (("states", ms.x, system.x), ("inputs", ms.u, system.u), ("disturbances", ms.d, system.d),
                       ("parameters", ms.p, system.p)):
        if not all(ca.is_equal(a[i], b[i]) for i in range(a.numel())):
            raise ConfigurationError(
                f"{who}: the maps were derived from another FlatSystem object ({ms.name!r}) whose {kind} are other "
                f"symbols than those of {system.name!r} (e.g. the model was built twice); the maps' expressions "
                "would have free variables. Derive the maps of the controlled system: derive_flatness(system)."
            )
    return maps

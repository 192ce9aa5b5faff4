"""What an MPC-DF controller is asked to do, resolved and validated once: :class:`FlatOCP`.

Call contract
-------------
``FlatOCP.build(system, maps, options, p=None, name=None) -> FlatOCP`` checks the options
against the system and its flatness maps and resolves every name into arrays: the weights, the
v box, the input limits, the constraint rows' coefficients, the weighted quantities in flat
coordinates, the reference bound to the maps and the operating point the constructed prediction
is linearized at. Nothing is compiled, condensed or solved here (that is
:func:`~flatmpc.controllers.mpc_df.problem.build_problem`'s work, from this record). Every error
is raised here, before anything is built, as a :class:`~flatmpc.errors.FlatMPCError` naming
the option and the fix.

The record is frozen and its arrays are read-only: every later stage reads it, none writes it.

Shapes (nx states, nu inputs, Np stages, NU = Np nu, nc constraint rows per stage, nq weighted
quantities, n_dbar = maps.n_dbar): ``Q``, ``Qf`` (nx, nx) [1/unit(x)^2]; ``R`` (nu, nu),
``Rbar`` (NU, NU) [1/unit(v)^2]; ``v_min``, ``v_max`` (nu,) [unit(v)]; ``u_min``, ``u_max`` (nu,)
[unit(u)] or None; ``row_a`` (nc, nx), ``row_lo``, ``row_hi`` (nc,) [unit of the row], soft rows
first; ``Cz`` (nq, nx), ``Cv`` (nq, nu), ``Cd`` (nq, n_dbar), ``q0`` (nq,), ``Wq`` (nq, nq);
``x_lin``, ``x_lo``, ``x_hi``, ``cost_offset`` (nx,) [unit(x)].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from flatmpc.controllers.mpc_df.options import MPCDFOptions, WeightSpec
from flatmpc.controllers.mpc_df.quantities import flat_quantity_matrices
from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference
from flatmpc.system import FlatSystem

__all__ = ["FlatOCP", "linear_path", "per_input", "weight_matrix"]


def weight_matrix(w: WeightSpec | None, names: Sequence[str], what: str) -> np.ndarray:
    """A state weight (nx, nx) from a mapping by state name, a diagonal (nx,) or a matrix; symmetric PSD.

    Raises UnknownOptionError for a state name the system does not have, DimensionError for a
    wrong shape, ConfigurationError for a non-finite or indefinite weight.
    """
    n = len(names)
    if w is None:
        return np.zeros((n, n))
    if isinstance(w, Mapping):
        q = np.zeros(n)
        for k, val in w.items():
            if k not in names:
                raise UnknownOptionError(f"state in MPCDFOptions.{what}", k, list(names))
            q[list(names).index(k)] = float(val)
        M = np.diag(q)
    else:
        M = np.asarray(w, dtype=float)
        if M.shape == (n,):
            M = np.diag(M)
        if M.shape != (n, n):
            raise DimensionError(f"MPCDFOptions.{what}: expected a mapping or an ({n}, {n}) array, received {M.shape}.")
    if not np.all(np.isfinite(M)) or np.min(np.linalg.eigvalsh(0.5 * (M + M.T))) < -1e-12 * max(1.0, np.abs(M).max()):
        raise ConfigurationError(f"MPCDFOptions.{what} must be finite, symmetric and positive semidefinite.")
    return 0.5 * (M + M.T)


def per_input(v: tuple[float, ...], nu: int, what: str) -> np.ndarray:
    """One value per input (nu,) from one value for all or one each; DimensionError otherwise."""
    a = np.asarray(v, dtype=float)
    if a.size == 1:
        a = np.full(nu, float(a[0]))
    if a.size != nu:
        raise DimensionError(f"MPCDFOptions.{what}: expected 1 or {nu} values, received {a.size}.")
    return a


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def linear_path(system: FlatSystem, maps: FlatnessMaps, path: str) -> bool:
    """Whether MPC-DF runs its linear path (``MPCDFOptions.state_map_path``): a linear state map unless
    ``"exact"`` is asked; ``"linear"`` on a map that is not linear raises ConfigurationError."""
    linear = maps.state_map_kind == "linear" and maps.linear_state_map is not None
    if path == "exact":
        return False
    if path == "linear" and not linear:
        raise ConfigurationError(
            f"MPCDFOptions.state_map_path='linear' needs a linear state map; {system.name!r} has a "
            f"{maps.state_map_kind} one. Use state_map_path='auto' or 'exact'."
        )
    return linear


@dataclasses.dataclass(frozen=True, eq=False)
class FlatOCP:
    """The optimal control problem MPC-DF solves on the flat chain, as asked (module docstring).

    Attributes
    ----------
    system, maps, options : FlatSystem, FlatnessMaps, MPCDFOptions
        The inputs, as given.
    p : numpy.ndarray, shape (n_p,)
        The parameters the controller is built for.
    name : str
        The controller's name in tables and messages.
    nx, nu, Np, NU, Ts : int, int, int, int, float
        Dimensions, horizon and sample time [s].
    n_dbar, n_dbar_orders : int
        The maps' disturbance vector size and its derivative orders (at least 1: the simulator
        hands over one order even to a disturbance-free map).
    slice_dbar : bool
        The map has no disturbance while the system has one: dbar is cut to ``n_dbar`` entries.
    preview_model, n_preview : bool, int
        ``disturbance_model == "preview"``, and the previewed samples the controller reads (Np or 0).
    linear : bool
        The step runs the linear path: a linear state map seen through its precomputed matrices
        (:func:`linear_path`; ``MPCDFOptions.state_map_path``).
    reference : BoundReference or None
        The reference bound to the maps.
    Q, Qf, R, Rbar, v_min, v_max : numpy.ndarray
        Stage and terminal state weights as given (the terminal cost's DARE part is added by the
        problem stage), input weight and its horizon block diagonal, the v box.
    quantities, Cz, Cv, Cd, q0, Wq : tuple of str, numpy.ndarray
        The weighted quantities ``q = Cz z + Cv v + Cd dbar + q0`` and their weights.
    row_a, row_lo, row_hi, row_labels, n_soft_rows : numpy.ndarray, tuple of str, int
        The state and quantity constraint rows per stage ``row_lo <= row_a x_i <= row_hi``
        (soft ones first, ``n_soft_rows`` of them) and their names.
    force_limits, u_min, u_max : bool, numpy.ndarray or None
        The actuator limits on u.
    n_limit_stages, n_hard_stages : int
        Stages whose input limits are QP rows, and of those the hard ones (the rest are soft).
    x_lin, x_lo, x_hi : numpy.ndarray
        The operating point the constructed prediction is linearized at (the reference at t = 0,
        else the origin) and the box the maps are verified on.
    cost_offset : numpy.ndarray
        (nx,) [unit(x)]: the constant part of x in the cost on the flat coordinates, x = S z + Dr dbar +
        cost_offset: a linear state map's offset x0 without a reference (the cost x'Qx regulates x to 0),
        else 0 (a reference's x_ref carries x0 too).
    """

    system: FlatSystem
    maps: FlatnessMaps
    options: MPCDFOptions
    p: np.ndarray
    name: str
    nx: int
    nu: int
    Np: int
    NU: int
    Ts: float
    n_dbar: int
    n_dbar_orders: int
    slice_dbar: bool
    preview_model: bool
    n_preview: int
    linear: bool
    reference: BoundReference | None
    Q: np.ndarray
    Qf: np.ndarray
    R: np.ndarray
    Rbar: np.ndarray
    v_min: np.ndarray
    v_max: np.ndarray
    quantities: tuple[str, ...]
    Cz: np.ndarray
    Cv: np.ndarray
    Cd: np.ndarray
    q0: np.ndarray
    Wq: np.ndarray
    row_a: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    row_labels: tuple[str, ...]
    n_soft_rows: int
    force_limits: bool
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    n_limit_stages: int
    n_hard_stages: int
    x_lin: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    cost_offset: np.ndarray

    @classmethod
    def build(cls, system: FlatSystem, maps: FlatnessMaps, options: MPCDFOptions, p: np.ndarray | None = None,
              name: str | None = None) -> FlatOCP:
        """Check ``options`` against ``system`` and ``maps`` and resolve them (module docstring).

        Raises
        ------
        ConfigurationError
            Options of another type, maps of another system, an indefinite R, quantity weights
            on a nonlinear state map.
        DimensionError
            p, a weight or a per-input value of the wrong size.
        UnknownOptionError
            A state or quantity name the system does not have.
        """
        if not isinstance(options, MPCDFOptions):
            raise ConfigurationError(
                f"MPCDFController: options must be MPCDFOptions, received {type(options).__name__}. "
                "Build them with MPCDFOptions(Ts=..., Np=..., Q=..., R=...) or use make_mpc_df."
            )
        from flatmpc.flatness.maps import check_maps_match

        check_maps_match(system, maps, "MPCDFController")
        o = options
        nx, nu, Np = system.nx, system.nu, o.Np
        p_arr = system.p_default if p is None else np.asarray(p, dtype=float).reshape(-1)
        if p_arr.shape != (system.n_p,):
            raise DimensionError(f"MPCDFController: p must have shape ({system.n_p},), received {p_arr.shape}.")
        preview = o.disturbance_model == "preview"
        linear = linear_path(system, maps, o.state_map_path)
        names = system.state_names
        reference = o.reference.bind(maps) if o.reference is not None else None

        r = np.asarray(o.R, dtype=float)
        if r.ndim == 0:
            r = np.full(nu, float(r))
        R = np.diag(r) if r.ndim == 1 else r
        if R.shape != (nu, nu):
            raise DimensionError(f"MPCDFOptions.R: expected 1, {nu} or ({nu}, {nu}) weights, received {r.shape}.")
        if np.min(np.linalg.eigvalsh(0.5 * (R + R.T))) <= 0:
            raise ConfigurationError("MPCDFOptions.R must be positive definite (the QP needs a strictly convex cost).")
        v_min, v_max = per_input(o.v_min, nu, "v_min"), per_input(o.v_max, nu, "v_max")

        qnames = system.quantity_names
        for k in o.quantities:
            if k not in qnames:
                raise UnknownOptionError("quantity in MPCDFOptions.quantities", k, qnames)
        nq = len(o.quantities)
        if nq and not linear:
            raise ConfigurationError(
                f"MPCDFOptions.quantities: quantity weights need a linear state map; {system.name!r} has a "
                f"{maps.state_map_kind} one (relinearized every step). Weight the states in Q, or use NMPC."
            )
        v_scale = np.where(np.isfinite(v_min) & np.isfinite(v_max), np.maximum(np.abs(v_min), np.abs(v_max)), 1.0)
        Cz, Cv, Cd, q0 = flat_quantity_matrices(system, maps, tuple(o.quantities), p_arr, v_scale=v_scale)
        Wq = np.diag(np.array(list(o.quantities.values()), dtype=float).reshape(nq))

        cons = (*o.soft_constraints, *o.state_constraints)  # soft ones first (limits_support.SoftRowsQP)
        force = o.u_min is not None
        n_limit = Np if o.input_limit_stages is None else min(o.input_limit_stages, Np)
        n_hard = n_limit if o.input_hard_stages is None else min(o.input_hard_stages, n_limit)
        x_lin = (np.zeros(nx) if reference is None
                 else np.asarray(reference.x(0.0, p=p_arr), dtype=float).reshape(-1))
        # the cost weighs x (x'Qx, or x - x_ref): where x = S z + Dr dbar + x0 and no reference cancels x0, the
        # cost in z keeps it (a linear term)
        cost_offset = maps.state_map_offset(p_arr) if linear and reference is None else np.zeros(nx)
        return cls(
            system=system, maps=maps, options=o, p=_frozen(p_arr),
            name=name or ("mpc-df-preview" if preview else "mpc-df"),
            nx=nx, nu=nu, Np=Np, NU=Np * nu, Ts=float(o.Ts),
            n_dbar=maps.n_dbar, n_dbar_orders=max(1, maps.n_dbar_orders),
            slice_dbar=maps.n_dbar_orders == 0 and system.nd > 0,
            preview_model=preview, n_preview=Np if preview else 0, linear=linear, reference=reference,
            Q=_frozen(weight_matrix(o.Q, names, "Q")), Qf=_frozen(weight_matrix(o.terminal, names, "terminal")),
            R=_frozen(R), Rbar=_frozen(np.kron(np.eye(Np), R)), v_min=_frozen(v_min), v_max=_frozen(v_max),
            quantities=tuple(o.quantities), Cz=_frozen(Cz), Cv=_frozen(Cv), Cd=_frozen(Cd), q0=_frozen(q0),
            Wq=_frozen(Wq),
            row_a=_frozen(np.array([sc.vector(names) for sc in cons]).reshape(-1, nx)),
            row_lo=_frozen(np.array([sc.lo for sc in cons], dtype=float)),
            row_hi=_frozen(np.array([sc.hi for sc in cons], dtype=float)),
            row_labels=tuple(sc.name for sc in cons), n_soft_rows=len(o.soft_constraints),
            force_limits=force,
            u_min=_frozen(per_input(o.u_min, nu, "u_min")) if force else None,
            u_max=_frozen(per_input(o.u_max, nu, "u_max")) if force else None,
            n_limit_stages=n_limit, n_hard_stages=n_hard,
            x_lin=_frozen(x_lin), cost_offset=_frozen(cost_offset),
            x_lo=_frozen(np.array([sig.range[0] for sig in system.states], dtype=float)),
            x_hi=_frozen(np.array([sig.range[1] for sig in system.states], dtype=float)),
        )

    def __repr__(self) -> str:
        nc = self.row_a.shape[0]
        rows = (f", {nc} constraint row(s) per stage ({self.n_soft_rows} soft: {', '.join(self.row_labels)})"
                if nc else "")
        lim = (f", input limits {self.u_min.tolist()} .. {self.u_max.tolist()}"  # type: ignore[union-attr]
               if self.force_limits else "")
        ref = f", reference {self.reference!r}" if self.reference is not None else ", regulation to the flat origin"
        return (f"FlatOCP({self.name!r} on {self.system.name!r}: nx={self.nx}, nu={self.nu}, Np={self.Np}, "
                f"Ts={self.Ts:g} s{rows}{lim}{ref})")

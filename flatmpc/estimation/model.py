"""The estimators' augmented model: the system's states with its disturbances as states, discretized
with the plant's hold.

Call contract
-------------
``build_model(system, sensors, options, Ts=..., n_dbar_orders=..., n_preview=..., hold=..., maps=...,
substeps=..., input_limits=...) -> AugmentedModel``

=========  ===========  ======================================================================
symbol     shape        meaning
=========  ===========  ======================================================================
s          (ns,)        augmented state: x (nx), then for each disturbance d_i its chain
                        c_i = [d_i, d_i', ..., d_i^(q_i - 1)] (q_i = 1 for a constant)
w          (nw,)        the input held over the step: u (``hold="zoh"``, nw = nu) or [v; u_hold]
                        (``"inner_loop"``, nw = 2 nu: v held and u = input_map(x, v, dbar(c))
                        at every RK4 stage, u_hold where the map is singular, as the plant does)
y          (ny,)        the sensors' measurements (:mod:`flatmpc.sensors`)
p          (np,)        the model's parameters
=========  ===========  ======================================================================

* ``F(s, w, p) -> s_next``: RK4 with the plant's substeps on
  ``x' = f(x, u, d = [c_i[0]], p)``, ``c_i' = A_i c_i`` (the disturbance moves inside the step
  along its chain, as the road does for the plant);
* ``H(s, w, p) -> y``: the sensors at (x, u, d), u the input acting just before the sample: w
  itself (zoh) or the inner loop's input map at (x, v, dbar(c));
* ``dbar = Sel s``: the controller's dbar (``n_dbar_orders`` orders, derivative-major, orders a
  chain does not hold are zero); ``preview = Pre s``: dbar at t + (j + 1) Ts, j < n_preview, the
  chain's noise-free prediction ``expm(A_i (j + 1) Ts) c_i``;
* ``Qd``: the discrete process noise, exact (Van Loan) for the chains, ``diag(process_std^2) Ts``
  for the states; ``R = diag(sigma^2)`` from the sensors; ``P0`` diagonal from the options.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.estimation.options import DisturbanceModel, EstimatorOptions, default_bandwidth
from flatmpc.sensors import SensorSet
from flatmpc.system import FlatSystem

__all__ = ["AugmentedModel", "build_model", "chain_matrix"]


def chain_matrix(q: int, leak: float) -> np.ndarray:
    """A of ``c' = A c`` for a chain of length q: ones on the superdiagonal, the last row -a of
    ``(s + leak)^q`` (zeros for leak = 0), shape (q, q)."""
    A = np.diag(np.ones(q - 1), 1) if q > 1 else np.zeros((1, 1))
    if leak > 0:
        coeffs = np.poly(-leak * np.ones(q))  # s^q + a_(q-1) s^(q-1) + ... + a_0, highest first
        A[-1, :] = -coeffs[1:][::-1]
    return A


def _van_loan(A: np.ndarray, GQG: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Qd) of x' = A x + w, E[w w'] = GQG delta: exact discretization over Ts."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = GQG
    M[n:, n:] = A.T
    E = expm(M * Ts)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


@dataclass(frozen=True, eq=False)
class AugmentedModel:
    """The augmented discrete model and its noise (module docstring).

    Attributes
    ----------
    system : FlatSystem
    sensors : SensorSet
    Ts : float
    hold : {"zoh", "inner_loop"}
    names : tuple of str
        Names of the augmented state's entries (states, then ``zr``, ``zr_d1``, ...).
    nx, ns, nw, ny, n_dbar, n_preview : int
    chains : tuple of (name, start, q, kind)
        Where each disturbance's chain sits in s.
    F, H : casadi.Function
        ``F(s, w, p) -> s_next``, ``H(s, w, p) -> y`` (SX).
    s_sym, w_sym, p_sym : casadi.SX
        The symbols F and H are built on.
    f_expr, h_expr : casadi.SX
        F's and H's expressions in them.
    Sel : numpy.ndarray, shape (n_dbar, ns)
    Pre : numpy.ndarray, shape (n_preview * n_dbar, ns)
        Row block j: dbar at t + (j + 1) Ts.
    Qd : numpy.ndarray, shape (ns, ns)
    R : numpy.ndarray, shape (ny, ny)
    P0_diag : numpy.ndarray, shape (ns,)
    y_units : tuple of str
    """

    system: FlatSystem
    sensors: SensorSet
    Ts: float
    hold: str
    names: tuple[str, ...]
    nx: int
    ns: int
    nw: int
    ny: int
    n_dbar: int
    n_preview: int
    chains: tuple[tuple[str, int, int, str], ...]
    F: ca.Function
    H: ca.Function
    s_sym: ca.SX
    w_sym: ca.SX
    p_sym: ca.SX
    f_expr: ca.SX
    h_expr: ca.SX
    Sel: np.ndarray
    Pre: np.ndarray
    Qd: np.ndarray
    R: np.ndarray
    P0_diag: np.ndarray
    y_units: tuple[str, ...]


def _half_width(rng: tuple[float, float]) -> float:
    return max(abs(float(rng[0])), abs(float(rng[1]))) or 1.0


def _per_state(value: float | Mapping[str, float] | None, system: FlatSystem, default: np.ndarray,
               where: str) -> np.ndarray:
    if value is None:
        return default
    if isinstance(value, Mapping):
        out = default.copy()
        for k, v in value.items():
            if k not in system.state_names:
                raise UnknownOptionError(f"state in EstimatorOptions.{where}", k, system.state_names)
            out[system.state_names.index(k)] = float(v)
        return out
    return np.full(system.nx, float(value))


def build_model(
    system: FlatSystem,
    sensors: SensorSet,
    options: EstimatorOptions,
    *,
    Ts: float,
    n_dbar_orders: int,
    n_preview: int = 0,
    hold: str = "zoh",
    maps: object = None,
    substeps: int = 4,
    input_limits: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
) -> AugmentedModel:
    """The augmented model of ``system`` for a controller reading ``n_dbar_orders`` orders of dbar.

    Raises
    ------
    UnknownOptionError
        A disturbance or state named in the options that the system does not have.
    ConfigurationError
        ``hold="inner_loop"`` without maps, or a chain shorter than a derivative the inner loop's
        input map needs.
    """
    from flatmpc.simulation.integrator import rk4_symbolic

    if hold not in ("zoh", "inner_loop"):
        raise UnknownOptionError("input hold", str(hold), ("zoh", "inner_loop"))
    if hold == "inner_loop" and maps is None:
        raise ConfigurationError("estimator: the inner-loop hold evaluates the input map and needs the flatness maps.")
    nx, nu, nd = system.nx, system.nu, system.nd
    rate = sensors.rate if sensors.rate is not None else 1.0 / float(Ts)  # the measurements' rate [Hz]
    for k in options.disturbances:
        if k not in system.disturbance_names:
            raise UnknownOptionError(f"disturbance of {system.name!r} in EstimatorOptions.disturbances", k,
                                     system.disturbance_names)
    n_orders = int(n_dbar_orders) if nd else 0
    inner_orders = int(getattr(maps, "n_dbar_orders", 0)) if hold == "inner_loop" else 0
    names = list(system.state_names)
    chains: list[tuple[str, int, int, str]] = []
    blocks: list[np.ndarray] = []
    noise: list[float] = []
    p0: list[float] = []
    start = nx
    for sig in system.disturbances:
        dm = options.disturbances.get(sig.name, DisturbanceModel("constant" if sig.constant else "chain"))
        assert isinstance(dm, DisturbanceModel)
        r = _half_width(sig.range)
        omega = 2.0 * math.pi * (dm.bandwidth if dm.bandwidth is not None else default_bandwidth(rate))
        if dm.kind == "constant":
            q = 1
            A = np.zeros((1, 1))
            inten = dm.intensity if dm.intensity is not None else (r / 10.0) ** 2
        else:
            q = dm.orders if dm.orders is not None else max(n_orders, inner_orders, 1)
            A = chain_matrix(q, dm.leak)
            inten = dm.intensity if dm.intensity is not None else r**2 * omega ** (2 * q - 1)
        if hold == "inner_loop" and dm.kind == "chain" and q < inner_orders:
            raise ConfigurationError(
                f"estimator: the inner loop's input map needs {inner_orders} orders of {sig.name!r}; its chain has "
                f"orders={q}. Give DisturbanceModel(orders={inner_orders}) or more."
            )
        d0 = dm.initial_std if dm.initial_std is not None else r
        chains.append((sig.name, start, q, dm.kind))
        names += [sig.name if j == 0 else f"{sig.name}_d{j}" for j in range(q)]
        blocks.append(A)
        noise.append(inten)
        p0 += [d0 * (omega**j if dm.kind == "chain" else 1.0) for j in range(q)]
        start += q
    ns = start
    nc = ns - nx
    Ac = np.zeros((nc, nc))
    GQG = np.zeros((nc, nc))
    off = 0
    for A, inten in zip(blocks, noise, strict=True):
        q = A.shape[0]
        Ac[off:off + q, off:off + q] = A
        GQG[off + q - 1, off + q - 1] = inten
        off += q

    # ------------------------------------------------------------- selections: dbar and preview
    n_dbar = n_orders * nd
    Sel = np.zeros((n_dbar, ns))
    for i, (_, st, q, _kind) in enumerate(chains):
        for j in range(min(q, n_orders)):
            Sel[j * nd + i, st + j] = 1.0
    Pre = np.zeros((int(n_preview) * n_dbar, ns))
    if n_preview and n_dbar:
        from scipy.linalg import expm

        for jp in range(int(n_preview)):
            Phi = expm(Ac * (jp + 1) * Ts) if nc else np.zeros((0, 0))
            block = np.zeros((nc, ns))
            block[:, nx:] = Phi
            Pre[jp * n_dbar:(jp + 1) * n_dbar] = Sel[:, nx:] @ block
    # ------------------------------------------------------------- noise
    half = np.array([_half_width(s.range) for s in system.states])
    pstd = _per_state(options.process_std, system, 1e-3 * half, "process_std")
    istd = _per_state(options.initial_std, system, 1e-3 * half, "initial_std")
    Qd = np.zeros((ns, ns))
    Qd[:nx, :nx] = np.diag(pstd**2 * Ts)
    if nc:
        Qd[nx:, nx:] = _van_loan(Ac, GQG, Ts)[1]
    sigma = sensors.noise_std(Ts)
    y_expr_sys, y_units = sensors.expressions(system)
    scale = np.array([_sensor_scale(system, s.name) for s in sensors.sensors])
    sigma = np.maximum(sigma, options.noise_floor * scale)
    R = np.diag(sigma**2)
    P0 = np.concatenate([istd, np.array(p0)]) ** 2
    P0 = np.maximum(P0, 1e-30)

    # ------------------------------------------------------------- symbolic F and H
    s = ca.SX.sym("s", ns)
    p = ca.SX.sym("p", system.n_p)
    nw = nu if hold == "zoh" else 2 * nu
    w = ca.SX.sym("w", nw)
    x = s[:nx]
    c = s[nx:]
    d_of = ca.vertcat(*[c[st - nx] for (_, st, _, _) in chains]) if nd else ca.SX(0, 1)
    f_u = None
    if hold == "inner_loop":
        from flatmpc.simulation.plant import _inner_rhs

        _, f_u, _sym = _inner_rhs(system, maps, input_limits)  # type: ignore[arg-type]
        nb = int(maps.n_dbar)  # type: ignore[union-attr]
        Sel_in = np.zeros((nb, nc))
        io = int(maps.n_dbar_orders)  # type: ignore[union-attr]
        for i, (_, st, q, _kind) in enumerate(chains):
            for j in range(min(q, io)):
                Sel_in[j * nd + i, st - nx + j] = 1.0
        Sel_in_dm = ca.DM(Sel_in)

    def u_of(xv: ca.SX, cv: ca.SX, wv: ca.SX, pv: ca.SX) -> ca.SX:
        if f_u is None:
            return wv
        return f_u(xv, wv, ca.mtimes(Sel_in_dm, cv) if nc else ca.SX(0, 1), pv)[0]

    sa = ca.SX.sym("sa", ns)
    wa = ca.SX.sym("wa", nw)
    pa = ca.SX.sym("pa", system.n_p)
    xa, ca_ = sa[:nx], sa[nx:]
    da = ca.vertcat(*[ca_[st - nx] for (_, st, _, _) in chains]) if nd else ca.SX(0, 1)
    xdot = system.f(xa, u_of(xa, ca_, wa, pa), da, pa)
    cdot = ca.mtimes(ca.DM(Ac), ca_) if nc else ca.SX(0, 1)
    none = ca.SX.sym("none", 0, 1)
    f_aug = ca.Function("f_aug", [sa, wa, none, pa], [ca.vertcat(xdot, cdot)])
    s_next = rk4_symbolic(f_aug, s, w, ca.SX(0, 2 * int(substeps) + 1), p, float(Ts), int(substeps))
    h_sys = ca.Function("h_sys", [system.x, system.u, system.d, system.p], [y_expr_sys])
    y = h_sys(x, u_of(x, c, w, p), d_of, p)
    F = ca.Function(f"{system.name}_est_F", [s, w, p], [s_next], ["s", "w", "p"], ["s_next"])
    H = ca.Function(f"{system.name}_est_H", [s, w, p], [y], ["s", "w", "p"], ["y"])
    return AugmentedModel(
        system=system, sensors=sensors, Ts=float(Ts), hold=hold, names=tuple(names), nx=nx, ns=ns, nw=nw,
        ny=sensors.ny, n_dbar=n_dbar, n_preview=int(n_preview), chains=tuple(chains), F=F, H=H, s_sym=s, w_sym=w,
        p_sym=p, f_expr=s_next, h_expr=y, Sel=Sel, Pre=Pre, Qd=Qd, R=R, P0_diag=P0, y_units=y_units,
    )


def _sensor_scale(system: FlatSystem, name: str) -> float:
    """A magnitude for a sensor's noise floor: the named signal's range half width, else 1."""
    for sig in (*system.states, *system.inputs, *system.disturbances):
        if sig.name == name:
            return _half_width(sig.range)
    return 1.0

"""The data the C sources of an MPC-DF step are generated from (the contract between extraction and generation).

Call contract
-------------
:class:`ExportData` (the step without QP rows) holds the dimensions, the CasADi Functions the C
evaluates per step (each a :class:`StepFunction` with the values of its constant inputs) and the
scaled box, decision scaling and Hessian. It is filled from a controller by
:func:`flatmpc.controllers.mpc_df.extraction.extract` and rendered by :mod:`flatmpc.cgen.render`.
:class:`RowsExportData` (the step with QP rows, :mod:`flatmpc.cgen.rows_step`) holds the kernel's
generated Functions, the arguments of its C constructors and the values of every field of its C
state; it is filled by :func:`flatmpc.controllers.mpc_df.extraction_rows.extract_rows` and rendered
by :mod:`flatmpc.cgen.render_rows`. Nothing here knows the controller.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from types import MappingProxyType

import casadi as ca
import numpy as np

__all__ = ["PER_STEP_INPUTS", "ExportData", "NonlinearExportData", "RowsExportData", "StepFunction", "c_buffer",
           "c_tag"]

PER_STEP_INPUTS = ("x", "dbar", "preview", "v_qp", "v", "xref", "vref")
"""Inputs of the exported CasADi Functions that change per step; every other input is constant."""


@dataclass(frozen=True)
class StepFunction:
    """A CasADi Function of the exported step and the values of its constant inputs.

    Attributes
    ----------
    function : casadi.Function
        Named inputs and outputs.
    constants : mapping of input name to numpy.ndarray
        The nonzeros of each constant input in CasADi's column-major order.
    """

    function: ca.Function
    constants: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class ExportData:
    """Everything the C export needs from one MPC-DF controller.

    Attributes
    ----------
    name : str
        The controller's name (``"mpc-df"`` / ``"mpc-df-preview"``).
    system_name : str
        The model's name.
    nx, nu, n_dbar, Np, NU : int
        Dimensions; ``NU = Np * nu``.
    preview : bool
        Whether ``step`` reads ``preview`` (Np x n_dbar, row-major).
    linear : bool
        True: one fused step function (z, gs, unconstrained plan, u); False: the general path.
    functions : mapping of role to StepFunction
        ``"step"`` and ``"u_qp"`` (linear: the controller's per-step function without, and with
        only, its ``u_qp`` output) or ``"lin"`` and ``"input_map"`` (general).
    lbs, ubs : numpy.ndarray, shape (NU,)
        Scaled box of Vs (may hold +-inf).
    Dv : numpy.ndarray, shape (NU,)
        Decision scaling [unit(v)].
    v_lo, v_hi : numpy.ndarray, shape (NU,)
        Unscaled bounds on V (the fallback clips to them).
    Hs : numpy.ndarray, shape (NU, NU)
        The scaled Hessian the controller holds now (linear path: constant).
    S_H : numpy.ndarray, shape (nx, nx)
        General path: the S at which Hs was built.
    hessian_update_tol : float
        General path: rebuild Hs when ``max|S - S_H| > tol * max|S_H|``.
    fast_path : bool
        Linear path: skip the QP when the unconstrained plan is inside the box (the controller's
        ``unconstrained_path``).
    max_iter : int
        QP iteration limit (the controller's ``options.max_iter``).
    reference_solver : str
        The controller's QP backend (only for reports).
    hold_last_u : bool
        A non-finite u is replaced by the last applied u (True) or by 0 (False), as the controller
        does on its path (``_finish_u`` / ``_nonfinite_u``).
    notes : tuple of str
        Python behaviours the C does not reproduce (printed by ``flatmpc export``).
    """

    name: str
    system_name: str
    nx: int
    nu: int
    n_dbar: int
    Np: int
    NU: int
    preview: bool
    linear: bool
    functions: MappingProxyType
    lbs: np.ndarray
    ubs: np.ndarray
    Dv: np.ndarray
    v_lo: np.ndarray
    v_hi: np.ndarray
    Hs: np.ndarray
    S_H: np.ndarray
    hessian_update_tol: float
    fast_path: bool
    max_iter: int
    reference_solver: str
    hold_last_u: bool = False
    notes: tuple[str, ...] = ()

    @property
    def tag(self) -> str:
        """A C identifier naming this controller, e.g. ``mpcdf_quarter_car``."""
        return c_tag(self.preview, self.system_name)


def c_tag(preview: bool, system_name: str) -> str:
    """The C prefix of an exported controller: ``mpcdf[_preview]_<model>``, a C identifier."""
    base = "mpcdf_preview" if preview else "mpcdf"
    return re.sub(r"[^A-Za-z0-9_]", "_", f"{base}_{system_name}").lower()


@dataclass(frozen=True)
class RowsExportData:
    """Everything the C export of MPC-DF's step with QP rows needs from one controller.

    Attributes
    ----------
    name, system_name : str
        The controller's and the model's names.
    functions : mapping of role to casadi.Function
        The kernel's generated Functions by role (``holdjac``, ``umap``, ``alpha``, ``sample`` (the first and
        the last not with ``fixed_hold``, the last not with ``state_hold``), and any further one the kernel calls), as
        :class:`flatmpc.cgen.rows_step.CompiledRowsStep` takes them.
    sizes : mapping of str to int
        ``nx, nu, n_dbar, n_p, Np, nc`` (state constraints per stage), ``n_stages`` (stages with
        actuator rows), ``n_more`` (re-linearized solves after the first), ``has_drift``, ``nd``,
        ``hermite_orders``, ``m`` (QP rows), ``n_soft``, ``iter_limit`` (DAQP's), ``nq`` (weighted
        quantities of the condensing), ``fixed_hold`` (1: a constant within-sample feedback, the kernel
        without the feedback along the plan and the residual, :mod:`flatmpc.cgen.rows_step`; absent: 0),
        ``state_hold`` (1: one feedback at the measured state and the last u, ``hold_update_along="state"``,
        no residual; absent: 0).
    reals : mapping of str to float
        ``tol`` (hold_update_tol), ``Ts`` [s], ``relin_tol``, ``primal_tol``, ``rec_lin``, ``rec_quad``
        (the recovery's penalty per row width: l1 / (2 cost_scale), l2 / cost_scale).
    arrays : mapping of str to numpy.ndarray
        The constructors' arrays, row-major: ``p``; the rows' QP ``soft`` (indices of the soft rows),
        ``q, h`` (their penalty), ``H (NU, NU), g, lb, ub (NU,), A (m, NU), l, u (m,), u_min, u_max (nu,),
        Dv (NU,)``, ``fscale`` (n_stages nu,; empty: each row's largest entry); the residual's
        ``M (nx, nx), N (nx, n_dbar), z0 (nx,), W1, W2 (Np, Np + 1)``.
    fields : mapping of str to numpy.ndarray
        The values written into the C state after construction (names of
        :data:`flatmpc.cgen.rows_step.FIELDS`, row-major, each of the field's size): what
        ``RowsEngine`` writes at construction and on ``reset``.
    condense : mapping of str to numpy.ndarray or float
        The arguments of the re-discretization and re-condensing's constructor
        (:class:`flatmpc.cgen.condense.CompiledCondense`: ``preview, A, B, d, Ts, S, Dr, Q3, R, Cz, Cv,
        Cd, q0, Wq, W1, W2, Dv, cost_scale, a, rs``; shapes there).
    reset_fields : tuple of str
        The fields ``reset`` writes again (the prediction a re-condensing replaces).
    recovery : mapping of str to numpy.ndarray
        The all-soft recovery's data: ``lbs, ubs`` (NU,) the scaled box, ``row_scale`` (nr,) the state
        rows' scale, ``row_width`` (m,) every row's limit width (``reals`` holds its penalty, ``rec_lin``
        and ``rec_quad``, per width).
    v_lo, v_hi : numpy.ndarray, shape (Np * nu,)
        The plan's bounds [unit(v)] (the fallback clips the shifted plan to them).
    hold_last_u : bool
        A non-finite u is replaced by the last applied u (True) or 0.
    preview : bool
        The controller's disturbance model is the preview (the step reads Np previewed dbar).
    notes : tuple of str
        Python behaviours the C does not reproduce (printed by ``flatmpc export``).
    fallback : mapping of str to object
        The fallback's and the input guard's data (:func:`flatmpc.export.fallback.fallback_data`: the flat and
        the plant LQR laws, the verified box, the decoupling check); filled by :func:`flatmpc.export.export_mpc_df`.
    """

    name: str
    system_name: str
    functions: MappingProxyType
    sizes: MappingProxyType
    reals: MappingProxyType
    arrays: MappingProxyType
    fields: MappingProxyType
    condense: MappingProxyType
    reset_fields: tuple[str, ...]
    recovery: MappingProxyType
    v_lo: np.ndarray
    v_hi: np.ndarray
    hold_last_u: bool
    preview: bool
    notes: tuple[str, ...] = ()
    fallback: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))

    @property
    def tag(self) -> str:
        """The C prefix (:func:`c_tag`)."""
        return c_tag(self.preview, self.system_name)

    @property
    def nx(self) -> int:
        """States."""
        return int(self.sizes["nx"])

    @property
    def nu(self) -> int:
        """Inputs."""
        return int(self.sizes["nu"])

    @property
    def n_dbar(self) -> int:
        """Entries of dbar (the disturbance and its derivatives)."""
        return int(self.sizes["n_dbar"])

    @property
    def Np(self) -> int:
        """Horizon [samples]."""
        return int(self.sizes["Np"])

    @property
    def NU(self) -> int:
        """Entries of the plan, Np * nu."""
        return self.Np * self.nu

    @property
    def linear(self) -> bool:
        """The step with rows takes linear state maps only."""
        return True


def c_buffer(a: np.ndarray, n: int, what: str) -> np.ndarray:
    """``a`` as a contiguous float64 copy of n values (the row-major data a C kernel reads).

    Raises
    ------
    ConfigurationError
        ``a`` does not hold n values (``what`` names it in the message).
    """
    from flatmpc.errors import ConfigurationError

    v = np.ascontiguousarray(np.asarray(a, dtype=float).reshape(-1))
    if v.size != n:
        raise ConfigurationError(f"{what} must have {n} values, received {v.size}.")
    return v


@dataclass(frozen=True)
class NonlinearExportData:
    """Everything the C export of MPC-DF's step with QP rows for a nonlinear state map needs from one controller
    (the kernel of :mod:`flatmpc.cgen.nonlinear_step`).

    Attributes
    ----------
    name, system_name : str
        The controller's and the model's names.
    functions : mapping of role to casadi.Function
        The kernel's generated Functions by role (``lin, ff, holdjac, hexp, acc, accx, alpha, u, umap``;
        None where the configuration lacks that part), as :class:`~flatmpc.cgen.nonlinear_step.CompiledNonlinearStep`
        takes them.
    sizes : mapping of str to int
        ``nx, nu, n_dbar, n_p, Np, nc`` (state constraints per stage), ``n_stages`` (stages with actuator rows),
        ``iterations`` (linearization_iterations), ``opts`` (the bits of ``nonlinear_step.OPTS``), ``n_hexp``
        (the hold exponential's size), ``m`` (QP rows), ``n_soft``, ``iter_limit`` (DAQP's), ``n_ref`` (entries
        of the run-time reference ``[z_ref (Np nx); v_ref (NU)]``, 0 without one that moves).
    reals : mapping of str to float
        ``lin_tol``, ``hold_tol``, ``cost_scale``, ``l1``, ``l2`` (the soft penalty), ``relin_tol``,
        ``primal_tol``, ``rec_lin``, ``rec_quad`` (the recovery's penalty per row width).
    arrays : mapping of str to numpy.ndarray
        The actuator rows' QP constructor's arrays (as :class:`RowsExportData`'s ``soft, q, h, H, g, lb, ub, A,
        l, u, u_min, u_max, Dv, fscale, p``).
    fields : mapping of str to numpy.ndarray
        The values written into the C state after construction (names of
        :data:`flatmpc.cgen.nonlinear_step.FIELDS`, flat row-major).
    reset_fields : tuple of str
        The fields ``reset`` writes again (the prediction a re-discretization replaces, the rows' scales).
    recovery : mapping of str to numpy.ndarray
        The all-soft recovery's ``lbs, ubs`` (NU,) and ``row_width`` (m,).
    v_lo, v_hi : numpy.ndarray, shape (Np * nu,)
        The plan's bounds [unit(v)] (the fallback clips the shifted plan to them).
    hold_last_u : bool
        A non-finite u is replaced by the last applied u (True) or 0.
    preview : bool
        The step reads Np previewed dbar.
    notes : tuple of str
        Python behaviours the C does not reproduce (printed by ``flatmpc export``).
    fallback : mapping of str to object
        The fallback's and the input guard's data (:func:`flatmpc.export.fallback.fallback_data`: the flat and
        the plant LQR laws, the verified box, the decoupling check); filled by :func:`flatmpc.export.export_mpc_df`.
    """

    name: str
    system_name: str
    functions: MappingProxyType
    sizes: MappingProxyType
    reals: MappingProxyType
    arrays: MappingProxyType
    fields: MappingProxyType
    reset_fields: tuple[str, ...]
    recovery: MappingProxyType
    v_lo: np.ndarray
    v_hi: np.ndarray
    hold_last_u: bool
    preview: bool
    notes: tuple[str, ...] = ()
    fallback: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))

    tag = RowsExportData.tag
    nx = RowsExportData.nx
    nu = RowsExportData.nu
    n_dbar = RowsExportData.n_dbar
    Np = RowsExportData.Np
    NU = RowsExportData.NU

    @property
    def linear(self) -> bool:
        """A nonlinear state map."""
        return False

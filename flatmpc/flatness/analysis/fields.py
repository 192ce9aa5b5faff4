"""Vector fields of the control-affine form, Lie brackets and rank tests on the box.

The system is written ``x' = f(x, d) + sum_i g_i(x, d) u_i`` with the parameters at their
defaults and the disturbance d a constant sampled in the box (as the derivation samples it). A
system that is not control-affine is analysed through its affine extension: every input
prolonged once (``x_e = (x, u)``, ``x_e' = (f(x, u, d), w)``, new inputs ``w = u'``).

Brackets: ``[a, b] = (db/dx) a - (da/dx) b``, ``ad_f b = [f, b]``. CasADi differentiates
``sign`` and ``floor`` as 0, which is the derivative away from their jumps.

Rank tests are numerical, at the Sobol samples of the box: each vector is written in the box's
scaled coordinates (component i divided by the half-width of state i) and normalized to unit
length; the rank counts singular values above ``rtol * max(shape)`` times the largest. A
bracket whose value is at most ``rtol`` times the size of its two terms counts as zero (the
terms cancel).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flatmpc.flatness.analysis.box import half_widths, sobol_samples
from flatmpc.flatness.extension import derivative_name
from flatmpc.system import FlatSystem

__all__ = ["AffineForm", "Field", "FieldSet", "affine_form", "bracket", "numeric_rank"]


@dataclass(frozen=True, eq=False)
class AffineForm:
    """``x' = f0(x, d) + g(x, d) u`` of a system (or of its affine extension).

    Attributes
    ----------
    x : casadi.SX
        State vector, shape (n, 1) (``(x, u)`` for the affine extension).
    state_names, input_names : tuple of str
        Names of the states and of the inputs of this form.
    d : casadi.SX
        Disturbance symbols (constants of the analysis), shape (nd, 1).
    f0 : casadi.SX
        Drift, shape (n, 1).
    g : casadi.SX
        Input vector fields as columns, shape (n, m).
    extended : bool
        True when the system is not control-affine and this is its affine extension.
    """

    x: ca.SX
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    d: ca.SX
    f0: ca.SX
    g: ca.SX
    extended: bool

    @property
    def n(self) -> int:
        """Number of states of this form."""
        return int(self.x.numel())

    @property
    def m(self) -> int:
        """Number of inputs of this form."""
        return int(self.g.shape[1])


def affine_form(system: FlatSystem) -> AffineForm:
    """The control-affine form of ``system`` (its affine extension when f is not affine in u)."""
    f = ca.substitute(system.f_expr, system.p, ca.DM(system.p_default)) if system.n_p else system.f_expr
    J = ca.jacobian(f, system.u)
    if not ca.depends_on(J, system.u):
        f0 = ca.simplify(ca.substitute(f, system.u, ca.DM.zeros(system.nu)))
        return AffineForm(system.x, system.state_names, system.input_names, system.d, f0, ca.simplify(J), False)
    nx, nu = system.nx, system.nu
    x = ca.vertcat(system.x, system.u)
    f0 = ca.vertcat(f, ca.SX.zeros(nu))
    g = ca.vertcat(ca.SX.zeros(nx, nu), ca.SX.eye(nu))
    names_u = tuple(derivative_name(n, 1) for n in system.input_names)
    return AffineForm(x, system.state_names + system.input_names, names_u, system.d, f0, g, True)


def bracket(a: ca.SX, b: ca.SX, x: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The two terms ``(db/dx) a`` and ``(da/dx) b`` of ``[a, b]`` (their difference is the bracket)."""
    return ca.jtimes(b, x, a), ca.jtimes(a, x, b)


def numeric_rank(M: np.ndarray, rtol: float) -> tuple[int, np.ndarray]:
    """Rank of ``M`` (singular values above ``rtol * max(shape) * s_max``) and its singular values."""
    if M.size == 0:
        return 0, np.zeros(0)
    s = np.linalg.svd(M, compute_uv=False)
    if not np.all(np.isfinite(s)) or s[0] <= 0:
        return 0, s
    return int(np.sum(s > rtol * max(M.shape) * s[0])), s


@dataclass(frozen=True, eq=False)
class Field:
    """A vector field: its symbolic form, its name and its scaled, normalized values at the samples.

    Attributes
    ----------
    name : str
        ``g_u``, ``ad_f g_u``, ``ad_f^2 g_u``, ``[g_a, g_b]``, ...
    expr : casadi.SX
        Shape (n, 1).
    values : numpy.ndarray
        Shape (n, N): at each sample, in the box's scaled coordinates, normalized to unit length
        (zero where the field is zero or its bracket terms cancel).
    norms : numpy.ndarray
        Shape (N,): the scaled length before normalizing.
    """

    name: str
    expr: ca.SX
    values: np.ndarray
    norms: np.ndarray


class FieldSet:
    """Evaluates vector fields of an :class:`AffineForm` at the Sobol samples of the box.

    Parameters
    ----------
    form : AffineForm
        The vector fields' system.
    system : FlatSystem
        The original system (for the box's ranges).
    ranges : mapping of name to (low, high)
        The box (:func:`~flatmpc.flatness.analysis.box.box_ranges`).
    n_samples, seed : int
        Number of Sobol samples (rounded up to a power of two) and their seed.
    rtol : float
        Relative rank tolerance (module docstring).
    """

    def __init__(
        self, form: AffineForm, system: FlatSystem, ranges: Mapping[str, tuple[float, float]],
        n_samples: int, seed: int, rtol: float,
    ) -> None:
        self.form = form
        self.rtol = float(rtol)
        names = form.state_names + system.disturbance_names
        self.sample_names = names
        self.samples = sobol_samples(system, ranges, names, n_samples, seed)
        self.n_samples = self.samples.shape[1]
        self.scale = half_widths(system, ranges, form.state_names)
        self._args = ca.vertcat(form.x, form.d)

    def point(self, k: int) -> dict[str, float]:
        """Sample ``k`` as ``{name: value}`` (states and disturbances)."""
        return {n: float(v) for n, v in zip(self.sample_names, self.samples[:, k], strict=True)}

    def _eval(self, exprs: Sequence[ca.SX]) -> list[np.ndarray]:
        fun = ca.Function("fields", [self._args], list(exprs))
        out = fun.map(self.n_samples)(self.samples)
        out = out if isinstance(out, tuple) else (out,)
        return [np.asarray(o, dtype=float).reshape(self.form.n, self.n_samples) / self.scale[:, None] for o in out]

    def _field(self, name: str, expr: ca.SX, raw: np.ndarray, size: np.ndarray | None = None) -> Field:
        norms = np.linalg.norm(raw, axis=0)
        keep = norms > 0 if size is None else norms > self.rtol * size
        keep &= np.isfinite(norms)
        values = np.where(keep, raw / np.where(keep, norms, 1.0), 0.0)
        return Field(name, expr, values, np.where(keep, norms, 0.0))

    def field(self, name: str, expr: ca.SX) -> Field:
        """A field evaluated at the samples."""
        return self._field(name, expr, self._eval([expr])[0])

    def bracket(self, name: str, a: Field, b: Field) -> Field:
        """``[a, b]`` evaluated at the samples (zero where its two terms cancel)."""
        t1, t2 = bracket(a.expr, b.expr, self.form.x)
        e = ca.simplify(t1 - t2)
        if all(e[i].is_zero() for i in range(e.numel())):
            return Field(name, e, np.zeros((self.form.n, self.n_samples)), np.zeros(self.n_samples))
        v1, v2 = self._eval([t1, t2])
        size = np.linalg.norm(v1, axis=0) + np.linalg.norm(v2, axis=0)
        return self._field(name, e, v1 - v2, size)

    def ranks(self, fields: Sequence[Field]) -> tuple[np.ndarray, np.ndarray]:
        """Per sample: the rank of the fields' matrix and its smallest kept singular value ratio.

        Returns
        -------
        ranks : numpy.ndarray of int, shape (N,)
        margin : numpy.ndarray, shape (N,)
            ``s_rank / s_max``: how far the rank is from dropping (1 for a single field).
        """
        ranks = np.zeros(self.n_samples, dtype=int)
        margin = np.zeros(self.n_samples)
        if not fields:
            return ranks, margin
        M = np.stack([f.values for f in fields], axis=1)  # (n, k, N)
        for k in range(self.n_samples):
            r, s = numeric_rank(M[:, :, k], self.rtol)
            ranks[k] = r
            margin[k] = float(s[r - 1] / s[0]) if r > 0 else 0.0
        return ranks, margin

    def excess(self, fields: Sequence[Field], extra: Field) -> tuple[np.ndarray, np.ndarray]:
        """Per sample: whether ``extra`` raises the rank of ``fields``, and its share outside their span.

        Returns
        -------
        raises : numpy.ndarray of bool, shape (N,)
        outside : numpy.ndarray, shape (N,)
            The new singular value ``s_(r+1) / s_max`` of the augmented matrix (0 when it does not raise it).
        """
        raises = np.zeros(self.n_samples, dtype=bool)
        outside = np.zeros(self.n_samples)
        M = np.stack([f.values for f in fields], axis=1) if fields else np.zeros((self.form.n, 0, self.n_samples))
        for k in range(self.n_samples):
            if extra.norms[k] == 0:
                continue
            r0, _ = numeric_rank(M[:, :, k], self.rtol)
            aug = np.column_stack([M[:, :, k], extra.values[:, k]])
            r1, s = numeric_rank(aug, self.rtol)
            if r1 > r0:
                raises[k] = True
                outside[k] = float(s[r0] / s[0])
        return raises, outside

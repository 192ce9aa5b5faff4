"""The Hessian MPC-DF's QP solves with: :class:`RunningHessian`, its one owner.

Call contract
-------------
``RunningHessian(terms, S)`` starts as the constructed problem's: ``H`` (NU, NU) unscaled, ``Hs`` its
scaled form (the QP's), ``W = blockdiag(S) Psi`` (Np nx, NU) the prediction it was condensed from and
``S_H`` (nx, nz) the state map's linearization it was built at. It changes in three ways, each a
method: a re-condensed prediction's terms (:meth:`use`), a nonlinear state map's re-linearization at a
moved S (:meth:`rebuild`, decided by :meth:`moved_from`), or a C kernel's memory in place of Hs
(:meth:`bind`, at construction, where the kernel re-condenses by itself). ``restore()`` returns to the
constructed values (copies), as ``reset()`` does after the steps moved them.
"""

from __future__ import annotations

import numpy as np

from flatmpc.controllers.mpc_df.problem import CondensedTerms

__all__ = ["RunningHessian"]


class RunningHessian:
    """The running Hessian and what it was built from (module docstring)."""

    def __init__(self, terms: CondensedTerms, S: np.ndarray) -> None:
        self.H, self.Hs, self.W = terms.H, terms.Hs, terms.W
        self.S_H = S.copy()
        self._constructed: dict[str, np.ndarray] | None = None

    def keep_constructed(self) -> None:
        """Remember the values ``restore`` returns to (copies; the end of the constructor, after ``bind``)."""
        self._constructed = {k: np.array(getattr(self, k), copy=True) for k in ("S_H", "H", "Hs", "W")}

    def restore(self) -> None:
        """Back to the remembered values (copies of them)."""
        for k, val in self._constructed.items():
            setattr(self, k, val.copy())

    def use(self, terms: CondensedTerms) -> None:
        """The Hessian of a re-condensed prediction (its terms' H, Hs, W)."""
        self.H, self.Hs, self.W = terms.H, terms.Hs, terms.W

    def bind(self, Hs: np.ndarray) -> None:
        """A C kernel's Hs (its memory, which the kernel rewrites) in place of this one."""
        self.Hs = Hs

    def take(self, H: np.ndarray, Hs: np.ndarray) -> None:
        """H and Hs computed elsewhere (a compiled step's outputs)."""
        self.H, self.Hs = H, Hs

    def moved_from(self, S: np.ndarray, tol: float) -> bool:
        """Whether S moved from ``S_H`` by more than ``tol`` (relative, max-norm) and is finite: then ``S_H``
        becomes S and the caller rebuilds (``hessian_update_tol``)."""
        ref = np.max(np.abs(self.S_H))
        moved = bool(np.max(np.abs(S - self.S_H)) > tol * ref and np.all(np.isfinite(S)))
        if moved:
            self.S_H[:] = S
        return moved

    def rebuild(self, W: np.ndarray, H: np.ndarray, Dv: np.ndarray, cost_scale: float) -> np.ndarray:
        """The Hessian ``H`` (symmetrized) of the prediction ``W`` and its scaled form (returned)."""
        self.W = W
        self.H = 0.5 * (H + H.T)
        self.Hs = Dv[:, None] * self.H * Dv[None, :] / cost_scale
        return self.Hs

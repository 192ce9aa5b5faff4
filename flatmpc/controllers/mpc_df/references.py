"""Reference tracking terms of MPC-DF (package docstring, "References").

Call contract
-------------
Mixed into :class:`~flatmpc.controllers.mpc_df.MPCDFController`. ``_setup_reference()``
(constructor, after the step function) sets the horizon readers of z_ref and v_ref and the
precomputed terms; nothing for ``reference=None`` (then ``_ref`` is None). Per step, when the
reference moved: ``_ref_linear_terms()`` (linear map: g0s plus the scaled reference terms, into
the step function's ``g0s`` input) or ``_ref_states()`` (nonlinear map: x_ref over the horizon).
``_ref_x0()`` is the QP warm start before any plan exists.

The C step with rows (:mod:`.c_engine_rows`) reads the same buffer (``_ref_buf`` = [Zref; Vref]) into its
state when the readers moved and computes the terms of ``_setup_reference_terms`` itself, at the
prediction it re-condenses in C (``templates/flatmpc_rows_ref.h``); ``_Kref`` is not used there.
"""

from __future__ import annotations

import numpy as np

from flatmpc.references.base import HorizonReader, ReferenceStates

__all__ = ["ReferenceMixin"]


class ReferenceMixin:
    """Reference tracking terms of :class:`MPCDFController` (module docstring)."""

    def _setup_reference(self) -> None:
        """Precomputed reference terms (package docstring, "References"); nothing for reference=None."""
        self._ref: HorizonReader | None = None
        self._ref_live = False
        ref = self.reference
        if ref is None:
            return
        o, Np, nx, NU, nb = self.options, self.Np, self.nx, self.NU, self.n_dbar
        # z_ref at the predicted samples t + i Ts, i = 1..Np; v_ref at the middle of each hold interval
        # [t + i Ts, t + (i+1) Ts), i = 0..Np-1 (a held v follows a smooth v_ref to O(Ts^2), not O(Ts))
        # one buffer [Zref (Np*nz); Vref (NU)] that both readers write into (views)
        self._ref_buf = np.zeros(Np * nx + NU)
        Zv, Vv = self._ref_buf[: Np * nx].reshape(Np, nx), self._ref_buf[Np * nx :].reshape(Np, self.nu)
        self._ref = HorizonReader(ref, o.Ts, np.arange(1, Np + 1), Z=Zv, V=np.zeros((Np, self.nu)))
        self._ref_v = HorizonReader(ref, o.Ts, np.arange(Np) + 0.5, Z=np.zeros((Np, nx)), V=Vv)
        self._ref_V = self._ref_buf[Np * nx :]  # v_ref at the hold intervals' middles, a view
        if self.linear:
            self._ref_g = np.zeros(NU)
            self._setup_reference_terms()
            self._ref_live = not self._ref.constant
            return
        self._ref_xs = ReferenceStates(self.maps, self.p, o.fast_mode, capacity=8 * Np)
        self._ref_X = np.zeros((Np, nx))  # x_ref(k+1..k+Np)
        self._ref_live = not (self._ref.constant and not (self.preview_model and nb))  # else x_ref is fixed
        self._ref_states()

    def _setup_reference_terms(self) -> None:
        """Linear state map: the reference's gradient matrix from the condensed terms, and g0s with it."""
        dv, c = self.Dv, self.cost_scale
        # g0s + K [Zref; Vref] with K = -Dv [W' Qbar blockdiag(S), Rbar] / c (package docstring)
        self._Kref = -(dv[:, None] * np.hstack([self.terms.WQS, self.Rbar])) / c
        self._ref_linear_terms()

    def _ref_linear_terms(self) -> None:
        """Linear state map: the scaled reference terms, then g0s with them (:meth:`_write_g0s`)."""
        np.matmul(self._Kref, self._ref_buf, out=self._ref_g)
        self._write_g0s()

    def _write_g0s(self) -> None:
        """Linear state map: the step's g0s input (the step function's, or the C step's): the constant part,
        the reference terms and the gradient of the residual along the plan (:mod:`.prediction`)."""
        arg = self._g0s_arg
        if self._ref is not None:
            np.add(self.terms.g0s, self._ref_g, out=arg)
        else:
            arg[:] = self.terms.g0s
        if self._Zr is not None:
            arg += self._g_res

    def _ref_states(self) -> None:
        """Nonlinear state map: x_ref = from_flat(z_ref, dbar_i) at k+1..k+Np (dbar_i as the prediction's).

        One from_flat call per distinct (z_ref, dbar_i) point, remembered (a stepped setpoint has
        a few distinct points; a planned trajectory's are new every step).
        """
        nb = self.n_dbar
        D = self._dpred.reshape(self.Np, nb) if (self.preview_model and nb) else None
        self._ref_xs.fill(self._ref.Z, D, self._ref_X)

    def _ref_x0(self) -> np.ndarray | None:
        """QP warm start before any plan exists: v_ref over the horizon (scaled), or None."""
        if self._ref is None:
            return None
        return self._ref_V / self.Dv

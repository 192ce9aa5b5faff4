"""Reference tracking of MPC-DF (package docstring, "References"): the reference's horizon and its terms.

Call contract
-------------
``ReferenceTracker(reference, Ts, Np, nx, nu, linear=..., maps=..., p=..., fast_mode=..., preview_states=...)``
owns the reference's runtime state: the horizon readers of z_ref (at t + i Ts, i = 1..Np) and v_ref
(at t + (i + 1/2) Ts, i = 0..Np-1, the middle of v_i's hold interval: a held v follows a smooth v_ref
to O(Ts^2), not O(Ts)), one buffer :attr:`buf` = [Zref (Np nx); Vref (NU)] both readers write into,
and what the step reads from it:

- a linear state map: :attr:`g` (NU,), the scaled reference terms ``K [Zref; Vref]`` of the linear
  term, ``K = -Dv [W' Qbar blockdiag(S), Rbar] / c`` from the condensed terms (:meth:`set_terms`,
  again whenever the prediction is re-condensed), refreshed by :meth:`refresh_terms` when the
  readers moved;
- a nonlinear state map: :attr:`X` (Np, nx), x_ref = from_flat(z_ref, dbar_i) at k+1..k+Np
  (:meth:`fill_states`), dbar_i the disturbance the prediction sees there: the previewed one (a preview
  model), or the current dbar held over the horizon (``holds_dbar``: the owner passes it each step to
  :meth:`hold`). The predicted states and x_ref then see the same disturbance, so a constant one
  leaves no offset (with x_ref at dbar = 0 the state weights had pulled the output off its setpoint by
  the state map's move Dr dbar: 5 cm on a 1 m lane change, 0.13 K on a furnace zone). A C step binds X
  to its own input buffer (:meth:`bind_states`): the tracker then writes x_ref there.

Per step the owner calls :meth:`moved` (both readers and the held dbar; True when the terms or x_ref are
to be recomputed); a constant reference (and, on a nonlinear map, no disturbance) is read once, at
construction. :meth:`warm_start` is the QP's start before any plan exists.

The C step with rows (:mod:`.c_engine_rows`) copies :attr:`buf` into its state when the readers
moved and computes the terms of :meth:`set_terms` itself, at the prediction it re-condenses in C
(``templates/flatmpc_rows_ref.h``); K is not used there.
"""

from __future__ import annotations

import numpy as np

from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.references.base import BoundReference, HorizonReader, ReferenceStates

__all__ = ["ReferenceTracker"]


class ReferenceTracker:
    """The reference's horizon and its terms in MPC-DF's QP (module docstring).

    Parameters
    ----------
    reference : BoundReference
        The reference bound to the flat output's chain.
    Ts : float
        Sample time [s].
    Np, nx, nu : int
        Horizon, flat coordinates (= states) and inputs.
    linear : bool
        True for a linear state map (the terms :attr:`g`), False for a nonlinear one (the states :attr:`X`).
    maps : FlatnessMaps
        The maps (``from_flat`` for x_ref; nonlinear maps only).
    p : numpy.ndarray
        Parameters (n_p,).
    fast_mode : str
        Evaluation path of ``from_flat``.
    preview_states : bool
        True when x_ref depends on the previewed disturbance (a preview model with dbar): it is then
        recomputed every step even for a constant reference.
    n_dbar : int
        Disturbance entries of the maps; on a nonlinear map without a preview model, x_ref holds the
        current ones (:meth:`hold`).
    """

    def __init__(self, reference: BoundReference, Ts: float, Np: int, nx: int, nu: int, *, linear: bool,
                 maps: FlatnessMaps, p: np.ndarray, fast_mode: str, preview_states: bool,
                 n_dbar: int) -> None:
        self.Np, self.nx, self.nu, self.linear = Np, nx, nu, linear
        NU = Np * nu
        self.buf = np.zeros(Np * nx + NU)
        """[Zref (Np nx); Vref (NU)] [unit(z), unit(v)]: the readers' buffer (the C steps' reference input)."""
        Zv, Vv = self.buf[: Np * nx].reshape(Np, nx), self.buf[Np * nx :].reshape(Np, nu)
        self.z = HorizonReader(reference, Ts, np.arange(1, Np + 1), Z=Zv, V=np.zeros((Np, nu)))
        """The reader of z_ref at t + i Ts, i = 1..Np (its ``Z`` (Np, nx) is a view of :attr:`buf`)."""
        self.v = HorizonReader(reference, Ts, np.arange(Np) + 0.5, Z=np.zeros((Np, nx)), V=Vv)
        """The reader of v_ref at the hold intervals' middles (its ``V`` is a view of :attr:`buf`)."""
        self.V = self.buf[Np * nx :]
        """v_ref over the horizon (NU,) [unit(v)], a view of :attr:`buf`."""
        self.g = np.zeros(NU) if linear else None
        """Linear state map: the scaled reference terms of the QP's linear term (NU,)."""
        self._K: np.ndarray | None = None
        self.X = None if linear else np.zeros((Np, nx))
        """Nonlinear state map: x_ref(k+1..k+Np) (Np, nx) [unit(x)]."""
        self._states = None if linear else ReferenceStates(maps, p, fast_mode, capacity=8 * Np)
        self.holds_dbar = bool(not linear and not preview_states and n_dbar)
        """Whether x_ref holds the current dbar over the horizon (:meth:`hold`)."""
        self._D = np.zeros((Np, n_dbar)) if self.holds_dbar else None
        self._follows_preview = not linear and preview_states  # x_ref anew every step, at the previewed dbar
        self.live = not self.z.constant or self._follows_preview or self.holds_dbar
        """Whether the step reads the reference again (else its terms are fixed after construction)."""

    @property
    def moves(self) -> bool:
        """Whether the reference's horizon moves (else [Zref; Vref] is fixed at construction)."""
        return not self.z.constant

    @property
    def Z(self) -> np.ndarray:
        """z_ref at t + i Ts, i = 1..Np (Np, nx) [unit(z)], a view of :attr:`buf`."""
        return self.z.Z

    def update(self, t: float) -> bool:
        """Read both readers at time t [s]; True when :attr:`buf` changed (both are always read)."""
        return self.z.update(t) | self.v.update(t)

    def hold(self, dbar: np.ndarray) -> bool:
        """Hold this step's dbar (n_dbar,) for x_ref (``holds_dbar``); True when it changed (else False, and
        always False when x_ref does not hold dbar)."""
        D = self._D
        if D is None or np.array_equal(D[0], dbar):
            return False
        D[:] = dbar
        return True

    def moved(self, t: float, dbar: np.ndarray) -> bool:
        """One step's reading of a live tracker: both readers at time t [s] and the held dbar (n_dbar,); True
        when the step must recompute the terms (:meth:`refresh_terms`) or x_ref (:meth:`fill_states`): the
        buffer or the held dbar changed, or x_ref follows the previewed dbar. False when not :attr:`live`."""
        return self.live and (self.update(t) | self.hold(dbar) or self._follows_preview)

    def set_terms(self, WQS: np.ndarray, Rbar: np.ndarray, Dv: np.ndarray, cost_scale: float) -> None:
        """Linear state map: K from the condensed terms (WQS = W' Qbar blockdiag(S), (NU, Np nx); Rbar
        (NU, NU); the decision scaling Dv (NU,) and cost scale c), then :attr:`g` with it."""
        self._K = -(Dv[:, None] * np.hstack([WQS, Rbar])) / cost_scale
        self.refresh_terms()

    def refresh_terms(self) -> None:
        """Linear state map: :attr:`g` = K [Zref; Vref] at the buffer's current reference."""
        np.matmul(self._K, self.buf, out=self.g)

    def fill_states(self, D: np.ndarray | None) -> None:
        """Nonlinear state map: :attr:`X` = from_flat(z_ref_i, dbar_i), dbar_i the rows of D (Np, n_dbar), else the
        held dbar (``holds_dbar``), else 0.

        One from_flat call per distinct (z_ref, dbar_i) point, remembered (a stepped setpoint has a few
        distinct points; a planned trajectory's are new every step).
        """
        self._states.fill(self.z.Z, D if D is not None else self._D, self.X)

    def bind_states(self, out: np.ndarray) -> None:
        """Nonlinear state map: write x_ref into ``out`` (Np, nx) from now on (a C step's input buffer)."""
        out[:] = self.X
        self.X = out

    def warm_start(self, Dv: np.ndarray) -> np.ndarray:
        """The scaled QP start before any plan exists: v_ref over the horizon / Dv (NU,)."""
        return self.V / Dv

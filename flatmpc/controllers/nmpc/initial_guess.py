"""The initial guess of each solve: the shifted previous solution, or a cold start.

:class:`_InitialGuessMixin` is a part of :class:`~flatmpc.controllers.nmpc.NMPCController`.
:meth:`_prepare_initial_guess` (x [unit(x)], shape (nx,)) writes the guess into the solver's
input buffers in scaled units: with ``warm_start`` and a previous plan, the primal and dual
solution shifted by one interval and x_0 = x; else :meth:`_cold_start`: on the reference
(X = x_ref, v = v_ref or u = input_map(x_ref, v_ref)) or x held over the horizon and zero input,
zero duals.
"""

from __future__ import annotations

import numpy as np


class _InitialGuessMixin:
    """Warm and cold starts of the NLP (module docstring)."""

    def _cold_start(self, x: np.ndarray) -> None:
        """Initial guess without a previous plan: on the reference (x_ref, v_ref / u_ref), or x held and 0."""
        X, C = self._W_X, self._W_C
        self._lam_x[:] = 0.0
        self._lam_g[:] = 0.0
        if self._ref is None:
            X[:, :] = (x / self._xs)[:, None]
            C[:, :] = 0.0
            return
        X[:, :] = self._ref_X.T / self._xs[:, None]
        X[:, 0] = x / self._xs
        V = self._ref.V[:-1]
        if self.decision == "v":
            C[:, :] = V.T / self._vs[:, None]
            return
        f, nbm = self._ref_u, self._n_dbar_maps
        for k in range(self._Np):
            f.arg["x"][:] = self._ref_X[k]
            f.arg["v"][:] = V[k]
            if nbm:
                f.arg["dbar"][:] = self._P_D[:nbm, k]
            f()
            C[:, k] = f.res["u"] / self._us

    def _prepare_initial_guess(self, x: np.ndarray) -> None:
        X = self._W_X
        xs = x / self._xs
        if not (self.options.warm_start and self._have_plan):
            self._cold_start(x)
            return
        # time advanced by one step: shift the last solution (primal and dual) by one interval;
        # after a fallback this shifts the previous guess again, which is again one step old
        LI, LD = self._g_idx.view(self._lam_g, "init"), self._g_idx.view(self._lam_g, "dyn")
        LI[:, 0] = LD[:, 0]  # the continuity multiplier of x_1 becomes that of x_0
        for vec, idx in ((self._w, self._w_idx), (self._lam_x, self._w_idx), (self._lam_g, self._g_idx)):
            for nm in ("X", "U", "V", "dyn", "v", "u", "S", "slo", "shi"):
                if nm in idx:
                    B = idx.view(vec, nm)
                    B[:, :-1] = B[:, 1:].copy()
        X[:, 0] = xs

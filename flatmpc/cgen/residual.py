"""Step 5 of MPC-DF's step with rows in C: the one-sample model's residual along the plan.

Call contract
-------------
``CompiledResidual(sample, nx, nu, n_dbar, nd, Np, hermite_orders, Ts, M, N, z0, W1, W2, p)``
generates the plant's sample along the plan (the controller's ``mpcdf_zoh_samples(X, U, D..., p)
-> Xn``, :mod:`flatmpc.controllers.mpc_df.prediction`) into C with
``templates/flatmpc_residual.c`` (one cached library). ``ok = k.eval(X, U, V, Dall, Ad, Bd, E1, E2,
Gr)`` computes, as ``RunningPrediction.apply_residual`` of the Python step, the propagated residual
:attr:`Zr` (Np, nx) and its gradient :attr:`g` (NU,) (``ok`` False: a non-finite residual, both
untouched). Shapes: X (Np, nx) the stage starts, U (Np, nu) the inputs there, V (NU,) the plan,
Dall (Np + 1, n_dbar) dbar over the horizon (the current one first), the stage hold Ad (Np, nx, nx),
Bd (Np, nx, nu), E1 and E2 (Np, nx, n_dbar), Gr (NU, Np nx); M (nx, nx), N (nx, n_dbar), z0 (nx,) the
linear state map z = M x + N dbar + z0; W1, W2 (Np, Np + 1) the disturbance's move over each sample;
``hermite_orders`` 0 (the quadratic through three previewed samples) or 2, 3.
"""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np

from flatmpc.cgen.cstate import OwnedKernel
from flatmpc.cgen.data import c_buffer as _buf
from flatmpc.cgen.force_qp import casadi_source
from flatmpc.cgen.units import template
from flatmpc.errors import ConfigurationError

__all__ = ["CompiledResidual", "residual_templates", "residual_texts"]


def residual_templates() -> list[str]:
    """The residual's C (after the generated ``flatmpc_res_sample``)."""
    return [template(n) for n in ("flatmpc_residual.h", "flatmpc_residual.c")]


def residual_texts(sample: ca.Function) -> list[str]:
    """One translation unit's texts: ``sample`` generated as ``flatmpc_res_sample``, then the residual's."""
    return [casadi_source({"flatmpc_res_sample": sample}), *residual_templates()]


class CompiledResidual(OwnedKernel):
    """Step 5 in C (module docstring)."""

    _FREE = "flatmpc_residual_free"

    def __init__(self, sample: ca.Function, nx: int, nu: int, n_dbar: int, nd: int, Np: int, hermite_orders: int,
                 Ts: float, M: np.ndarray, N: np.ndarray, z0: np.ndarray, W1: np.ndarray, W2: np.ndarray,
                 p: np.ndarray, library: ctypes.CDLL | None = None) -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        lib = library
        if lib is None:
            lib, why = load_library(one_translation_unit(*residual_texts(sample)), "the residual along the plan")
            if lib is None:
                raise ConfigurationError(f"CompiledResidual: {why}")
        self.nx, self.nu, self.nb, self.Np, self.NU = nx, nu, n_dbar, Np, Np * nu
        pp = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1))
        keep = [_buf(M, nx * nx, "M"), _buf(N, nx * n_dbar, "N") if n_dbar else np.zeros(1), _buf(z0, nx, "z0"),
                _buf(W1, Np * (Np + 1), "W1"), _buf(W2, Np * (Np + 1), "W2"), pp if pp.size else np.zeros(1)]
        vp = ctypes.c_void_p
        lib.flatmpc_residual_new.restype = ctypes.c_void_p
        k = lib.flatmpc_residual_new(nx, nu, n_dbar, nd, pp.size, Np, int(hermite_orders), ctypes.c_double(Ts),
                                     *(vp(a.ctypes.data) for a in keep))
        if not k:
            raise ConfigurationError("CompiledResidual: out of memory.")
        self._lib, self._k = lib, vp(k)
        self.Zr = np.zeros((Np, nx))
        """The propagated residual of the last successful eval (Np, nx) [unit(z)]."""
        self.g = np.zeros(Np * nu)
        """Its gradient in the scaled QP (NU,)."""

    def eval(self, X: np.ndarray, U: np.ndarray, V: np.ndarray, Dall: np.ndarray, Ad: np.ndarray, Bd: np.ndarray,
             E1: np.ndarray, E2: np.ndarray, Gr: np.ndarray) -> bool:
        """Zr and g for one step (module docstring); False when the residual is not finite."""
        nx, nu, nb, Np, NU = self.nx, self.nu, self.nb, self.Np, self.NU
        arrs = [_buf(X, Np * nx, "X"), _buf(U, Np * nu, "U"), _buf(V, NU, "V"),
                _buf(Dall, (Np + 1) * nb, "Dall") if nb else np.zeros(1), _buf(Ad, Np * nx * nx, "Ad"),
                _buf(Bd, Np * nx * nu, "Bd"), _buf(E1, Np * nx * nb, "E1") if nb else np.zeros(1),
                _buf(E2, Np * nx * nb, "E2") if nb else np.zeros(1), _buf(Gr, NU * Np * nx, "Gr")]
        vp = ctypes.c_void_p
        return bool(self._lib.flatmpc_residual_eval(self._k, *(vp(a.ctypes.data) for a in arrs),
                                                    vp(self.Zr.ctypes.data), vp(self.g.ctypes.data)))

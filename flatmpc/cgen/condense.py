"""Step 4 of MPC-DF's step with rows in C: the stage hold re-discretized and the prediction re-condensed.

Call contract
-------------
``k = CompiledCondense(nx, nu, nb, Np, preview, A, B, d, Ts, S, Dr, Q3, R, Cz, Cv, Cd, q0, Wq, W1, W2, Dv,
cost_scale, a, rs, xc=None)`` compiles ``templates/flatmpc_condense.c`` (hand-written C, no generated code:
one cached library for every model) and copies the constants in; ``library=`` binds a larger
kernel's library that holds the same sources instead (:mod:`.rows_step`). Per use::

    ok, hold, s = k.hold(K, Kd)      # K (Np, nu, nx), Kd (Np, nu, nb) -> Ad, Bd, E1, E2 per stage
    out = k.run(hold)                # Phi, Psi, W3, Hs, Fs, Gs, Gds, g0s, Gr, Kz, Astate, drift
    Zd = k.drift(hold, Dall)         # the drift of z(k+1..k+Np) for dbar over the horizon (per step)

``hold`` is :func:`flatmpc.controllers.mpc_df.hold.discretize_feedback` (the top rows of the u-held
chain's exponential, through the phi functions of ``A + B K_i``, doublings chosen per stage from the
balanced norm ``||D^-1 (A + B K_i) Ts D||_1``, d (nx,) powers of two); ``run`` is the controller's
``_condense`` on a stage hold followed by ``_build_state_rows(rescale=False)``: the arrays of
``templates/flatmpc_condense.h`` with the shapes listed there (``drift``: whether the drift enters;
``Zd`` equals ``Pd @ Dall`` of :func:`~flatmpc.controllers.mpc_df.hold.drift_prediction`).
Constants: the chain A (nx, nx), B (nx, nu); the state map S (nx, nx), Dr (nx, nb); Q3 (Np, nx, nx)
the stage weights (terminal included), R (nu, nu); the weighted quantities Cz (nq, nx), Cv (nq, nu),
Cd (nq, nb), q0 (nq,), Wq (nq, nq); W1, W2 (Np, Np + 1) the drift windows; Dv (NU,), cost_scale the
scaling; a (nc, nx) the state constraints, rs (Np nc,) their rows' fixed scale; xc (nx,) the cost's state offset
(x = S z + Dr dbar + xc in the stage cost: a linear state map's offset without a reference; None: zeros).
"""

from __future__ import annotations

import ctypes

import numpy as np

from flatmpc.cgen.cstate import OwnedKernel
from flatmpc.cgen.data import c_buffer as _buf
from flatmpc.errors import ConfigurationError

__all__ = ["CONDENSE_TEXTS", "CompiledCondense", "condense_defines", "condense_templates"]

CONDENSE_TEXTS = ("flatmpc_condense.h", "flatmpc_condense.c")
"""The re-discretization's and condensing's files in ``templates/``."""

_OUT = ("Phi", "Psi", "W3", "Hs", "Fs", "Gs", "Gds", "g0s", "Gr", "Kz", "Astate")


def condense_defines(nx: int | None = None, nu: int | None = None, nb: int | None = None) -> list[str]:
    """The lines ``#define FLATMPC_CD_NX nx`` (``_NU``, ``_NB``) of the sizes given."""
    return [f"#define FLATMPC_CD_{n} {int(v)}" for n, v in (("NX", nx), ("NU", nu), ("NB", nb)) if v is not None]


def condense_templates(nx: int | None = None, nu: int | None = None, nb: int | None = None) -> list[str]:
    """The texts of :data:`CONDENSE_TEXTS` for a library build (one translation unit's order,
    :mod:`flatmpc.cgen.units`); with the sizes given, compiled in (``FLATMPC_CD_NX``, ``_NU``, ``_NB``: the
    small products unrolled; the same code without them)."""
    from flatmpc.cgen.units import sizes, template

    head = condense_defines(nx, nu, nb)
    return [*([sizes("\n".join(head) + "\n")] if head else []), *(template(n) for n in CONDENSE_TEXTS)]


class CompiledCondense(OwnedKernel):
    """Step 4 in C (module docstring)."""

    _FREE = "flatmpc_condense_free"

    def __init__(self, nx: int, nu: int, nb: int, Np: int, preview: bool, A: np.ndarray, B: np.ndarray,
                 d: np.ndarray, Ts: float, S: np.ndarray, Dr: np.ndarray, Q3: np.ndarray, R: np.ndarray,
                 Cz: np.ndarray, Cv: np.ndarray, Cd: np.ndarray, q0: np.ndarray, Wq: np.ndarray, W1: np.ndarray,
                 W2: np.ndarray, Dv: np.ndarray, cost_scale: float, a: np.ndarray, rs: np.ndarray,
                 xc: np.ndarray | None = None, library: ctypes.CDLL | None = None) -> None:
        from flatmpc.compiled.codegen import load_library, one_translation_unit

        lib = library
        if lib is None:
            lib, why = load_library(one_translation_unit(*condense_templates(nx, nu, nb)), "the condensing")
            if lib is None:
                raise ConfigurationError(f"CompiledCondense: {why}")
        nq, nc, NU = int(np.shape(q0)[0]), int(np.shape(a)[0]), Np * nu
        self.nx, self.nu, self.nb, self.Np, self.NU, self.nq, self.nc = nx, nu, nb, Np, NU, nq, nc

        def opt(x: np.ndarray, n: int, what: str) -> np.ndarray:
            return _buf(x, n, what) if n else np.zeros(1)

        keep = [_buf(A, nx * nx, "A"), _buf(B, nx * nu, "B"), _buf(d, nx, "d"), _buf(S, nx * nx, "S"),
                opt(Dr, nx * nb, "Dr"), _buf(Q3, Np * nx * nx, "Q3"), _buf(R, nu * nu, "R"), opt(Cz, nq * nx, "Cz"),
                opt(Cv, nq * nu, "Cv"), opt(Cd, nq * nb, "Cd"), opt(q0, nq, "q0"), opt(Wq, nq * nq, "Wq"),
                _buf(W1, Np * (Np + 1), "W1"), _buf(W2, Np * (Np + 1), "W2"), _buf(Dv, NU, "Dv"),
                opt(a, nc * nx, "a"), opt(rs, Np * nc, "rs"),
                _buf(np.zeros(nx) if xc is None else xc, nx, "xc")]
        vp = ctypes.c_void_p
        ptr = [vp(x.ctypes.data) for x in keep]
        lib.flatmpc_condense_new.restype = ctypes.c_void_p
        k = lib.flatmpc_condense_new(nx, nu, nb, Np, nq, nc, int(bool(preview)), *ptr[:3], ctypes.c_double(Ts),
                                     *ptr[3:15], ctypes.c_double(cost_scale), *ptr[15:])
        if not k:
            raise ConfigurationError("CompiledCondense: out of memory.")
        self._lib, self._k = lib, vp(k)
        nr = Np * nc
        self._shapes = {"Phi": (Np * nx, nx), "Psi": (Np * nx, NU), "W3": (Np * nx, NU),
                        "Hs": (NU, NU), "Fs": (NU, nx), "Gs": (NU, Np * nb), "Gds": (NU, nb), "g0s": (NU,),
                        "Gr": (NU, Np * nx), "Kz": (nr, nx), "Astate": (nr, NU)}

    def hold(self, K: np.ndarray, Kd: np.ndarray) -> tuple[bool, dict[str, np.ndarray], int]:
        """``(finite, {"Ad", "Bd", "E1", "E2"}, doublings)`` of the stage hold for K, Kd (module docstring)."""
        nx, nu, nb, Np = self.nx, self.nu, self.nb, self.Np
        Kc = _buf(K, Np * nu * nx, "K")
        Kdc = _buf(Kd, Np * nu * nb, "Kd") if nb else np.zeros(1)
        out = {"Ad": np.zeros((Np, nx, nx)), "Bd": np.zeros((Np, nx, nu)), "E1": np.zeros((Np, nx, nb)),
               "E2": np.zeros((Np, nx, nb))}
        bufs = [o if o.size else np.zeros(1) for o in out.values()]
        s = ctypes.c_int()
        vp = ctypes.c_void_p
        ok = self._lib.flatmpc_condense_hold(self._k, vp(Kc.ctypes.data), vp(Kdc.ctypes.data),
                                             *(vp(b.ctypes.data) for b in bufs), ctypes.byref(s))
        return bool(ok), out, int(s.value)

    def run(self, hold: dict[str, np.ndarray], held: bool = False) -> dict[str, np.ndarray]:
        """The condensed prediction of a stage hold (module docstring); ``"drift"``: a bool array. ``held``: the
        hold is the last :meth:`hold`'s own output, whose factors E = T Kd then carry the drift's terms (the
        kernel's path, ``flatmpc_condense_run_held``)."""
        nx, nu, nb, Np = self.nx, self.nu, self.nb, self.Np
        ins = [_buf(hold["Ad"], Np * nx * nx, "Ad"), _buf(hold["Bd"], Np * nx * nu, "Bd"),
               _buf(hold["E1"], Np * nx * nb, "E1") if nb else np.zeros(1),
               _buf(hold["E2"], Np * nx * nb, "E2") if nb else np.zeros(1)]
        out = {n: np.zeros(self._shapes[n]) for n in _OUT}
        bufs = [o if o.size else np.zeros(1) for o in out.values()]
        vp = ctypes.c_void_p
        fn = self._lib.flatmpc_condense_run_held if held else self._lib.flatmpc_condense_run
        drift = fn(self._k, *(vp(b.ctypes.data) for b in ins),
                                               *(vp(b.ctypes.data) for b in bufs))
        out["drift"] = np.array(bool(drift))
        return out

    def drift(self, hold: dict[str, np.ndarray], Dall: np.ndarray) -> np.ndarray:
        """The drift (Np, nx) of z(k+1..k+Np) for dbar over the horizon Dall (Np + 1, nb), the current one first
        (``Pd @ Dall`` of :func:`flatmpc.controllers.mpc_df.hold.drift_prediction`)."""
        nx, nb, Np = self.nx, self.nb, self.Np
        ins = [_buf(hold["Ad"], Np * nx * nx, "Ad"), _buf(hold["E1"], Np * nx * nb, "E1"),
               _buf(hold["E2"], Np * nx * nb, "E2"), _buf(Dall, (Np + 1) * nb, "Dall")]
        out = np.zeros((Np, nx))
        vp = ctypes.c_void_p
        self._lib.flatmpc_condense_drift(self._k, *(vp(b.ctypes.data) for b in ins), vp(out.ctypes.data))
        return out

"""Where an input's flat input asks beyond what the input reaches at its limits: the input on that limit.

Call contract
-------------
``InputReach(system, maps, u_lo, u_hi, p, gain_tol)`` precomputes one Function (:func:`flat_input_at_limits`,
CasADi's buffer mode); ``beyond(x, v, dbar, u_last) -> n`` says how many inputs the flat input v asks
beyond their limits at x, with ``sat_mask`` (list of bool, nu) and ``u_sat`` (nu,) [unit(u)] the inputs
set and their limits; ``text(v)`` the reason, for an event; ``set_limits(u)`` puts them on their limits in
u, ``put_on_limits(u, v, why)`` only where the other inputs of u are finite, returning the event's text.
Per input i with two finite limits, v_i is
compared with ``flat_input(x, u)_i`` with u_i at each of its limits and the other inputs at the last
applied input (explicit: no inversion). An input map monotone in each input near x reaches nothing
beyond those values, so the input goes to the limit in v's direction (a valve asked for more heat than
fully open gives, where the inverse finds no u). An input whose mean gain over its limits,
``|v_hi - v_lo| / (u_hi - u_lo)``, is not above ``gain_tol`` (the decoupling's singular tolerance) does not
act on v at x: it has no direction there (a lever at its dead point, where rounding alone would pick
one), and is never set. The exported C step makes the same decision with the same data
(:attr:`InputReach.export_data`, ``flatmpc/cgen/templates/fallback.c.in``). Called only where the input map
gave no usable u: a step whose u is finite never reaches it; a call allocates nothing but the ``tolist`` of a
few floats.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.system import FlatSystem

__all__ = ["InputReach", "flat_input_at_limits"]


def flat_input_at_limits(flat_input: ca.Function, u_lo: np.ndarray, u_hi: np.ndarray) -> ca.Function:
    """The flat input at each input's limits, the others held: :meth:`InputGuard.beyond_limits`'s Function.

    Parameters
    ----------
    flat_input : casadi.Function
        ``flat_input(x, u, dbar, p) -> v`` (nu,), as in :class:`~flatmpc.flatness.maps.FlatnessMaps`.
    u_lo, u_hi : numpy.ndarray, shape (nu,)
        Input limits [unit(u)] (an infinite one gives NaN in its entry).

    Returns
    -------
    casadi.Function
        ``(x, u, dbar, p) -> (v_lo, v_hi)``, each (nu,): ``v_lo[i] = flat_input(x, u')[i]`` with
        ``u'`` = u except ``u'_i = u_lo[i]`` [unit(v_i)]; ``v_hi`` likewise at ``u_hi[i]``.
    """
    args = [ca.MX.sym(flat_input.name_in(i), *flat_input.size_in(i)) for i in range(flat_input.n_in())]
    x, u, dbar, p = args
    nu = int(u.size1())
    outs = []
    for lim in (u_lo, u_hi):
        vs = []
        for i in range(nu):
            if not np.isfinite(lim[i]):
                vs.append(ca.MX(np.nan))
                continue
            ui = ca.vertcat(*[ca.MX(float(lim[i])) if j == i else u[j] for j in range(nu)])
            vs.append(flat_input(x, ui, dbar, p)[i])
        outs.append(ca.vertcat(*vs))
    return ca.Function("flat_input_at_limits", args, outs, flat_input.name_in(), ["v_lo", "v_hi"])


class InputReach:
    """The inputs a flat input asks beyond their limits (module docstring).

    Parameters
    ----------
    system : FlatSystem
        The system.
    maps : FlatnessMaps
        Its maps (``flat_input``, ``v_names``).
    u_lo, u_hi : numpy.ndarray, shape (nu,)
        Input limits [unit(u)]; an input without two finite ones is never set.
    p : numpy.ndarray, shape (np,)
        Parameters, written into the Function's buffer once, here.
    gain_tol : float
        An input acts on its v only where ``|v_hi - v_lo| > gain_tol * (u_hi - u_lo)`` [unit(v) per unit(u)]
        (0: wherever the two differ).
    """

    def __init__(self, system: FlatSystem, maps: FlatnessMaps, u_lo: np.ndarray, u_hi: np.ndarray,
                 p: np.ndarray, gain_tol: float = 0.0) -> None:
        self.u_lo, self.u_hi = u_lo, u_hi
        self.input_names, self.v_names = system.input_names, maps.v_names
        self.function = flat_input_at_limits(maps.flat_input, u_lo, u_hi)
        self._fn = sf = FastFunction(self.function, "buffer")
        sf.arg["p"][:] = p
        lo, hi = u_lo, u_hi
        # the other inputs before any applied input: the middle of finite limits, else the finite one, else 0
        self._u_rest = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi),
                                np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi, 0.0)))
        # |v_hi - v_lo| at or below this is no direction (an infinite limit: never compared, NaN v)
        with np.errstate(invalid="ignore"):
            span = np.where(np.isfinite(lo) & np.isfinite(hi), hi - lo, 0.0)
        self._span_tol = (float(gain_tol) * span).tolist()
        self.u_sat = np.zeros(system.nu)
        self.sat_mask = [False] * system.nu

    def beyond(self, x: np.ndarray, v: np.ndarray, dbar: np.ndarray, u_last: np.ndarray | None) -> int:
        """How many inputs the flat input v asks beyond their limits at x; those set to that limit in ``u_sat``.

        For each input i with two finite limits, ``v_lo[i]``, ``v_hi[i]`` are the flat input's i-th entry
        with u_i at its low and high limit and the other inputs at ``u_last`` clipped to the limits (the
        middle of the limits before any input): :func:`flat_input_at_limits`, one call. Where the input
        map is monotone in u_i near x (its direction ``sign(v_hi[i] - v_lo[i])``, where ``|v_hi[i] - v_lo[i]|``
        exceeds the gain tolerance times the limits' width), a v_i beyond the value at a limit has no u_i
        inside the limits: u_i is that limit. ``sat_mask[i]`` says which inputs were
        set, ``u_sat`` holds their limits [unit(u)], :meth:`text` says why.

        Parameters
        ----------
        x : numpy.ndarray, shape (nx,)
            The measured state [unit(x)].
        v : numpy.ndarray, shape (nu,)
            The flat input asked (the plan's first move) [unit(v)].
        dbar : numpy.ndarray, shape (>= n_dbar,)
            The disturbance and its derivatives now.
        u_last : numpy.ndarray, shape (nu,), or None
            The last applied input [unit(u)].

        Returns
        -------
        int
            The number of inputs set (0: none; no two finite limits, x or v not finite, or v reachable).
        """
        sf = self._fn
        vl = v.tolist()
        s = sum(vl) + sum(x.tolist())
        if s - s != 0.0:  # nan or inf
            return 0
        sf.arg["x"][:] = x
        base = sf.arg["u"]
        if u_last is not None and np.all(np.isfinite(u_last)):
            np.clip(u_last, self.u_lo, self.u_hi, out=base)
        else:
            base[:] = self._u_rest
        if sf.arg["dbar"].size:
            sf.arg["dbar"][:] = dbar[: sf.arg["dbar"].size]
        sf()
        n = 0
        out, mask = self.u_sat, self.sat_mask
        for i, (vi, a, b, tol) in enumerate(zip(vl, sf.res["v_lo"].tolist(), sf.res["v_hi"].tolist(), self._span_tol,
                                                strict=True)):
            mask[i] = False
            if not (a - a == 0.0 and b - b == 0.0) or not abs(b - a) > tol:  # an infinite limit, or no direction
                continue
            up = b > a
            if (vi > b) if up else (vi < b):
                out[i], mask[i] = self.u_hi[i], True
            elif (vi < a) if up else (vi > a):
                out[i], mask[i] = self.u_lo[i], True
            n += mask[i]
        return n

    def set_limits(self, u: np.ndarray) -> None:
        """The inputs the last :meth:`beyond` set, on their limits in ``u`` (nu,) [unit(u)], in place."""
        for i, on in enumerate(self.sat_mask):
            if on:
                u[i] = self.u_sat[i]

    def put_on_limits(self, u: np.ndarray, v: np.ndarray, why: str) -> str | None:
        """The inputs the last :meth:`beyond` set, on their limits in ``u``, where every other input of ``u``
        is finite (the input map's own value): the ``"clip"`` event's text naming ``why`` the input map's u
        was not used. None, ``u`` untouched, when an input not set has no finite u either (the caller's law)."""
        before = u.tolist()
        rest = sum(ui for ui, on in zip(before, self.sat_mask, strict=True) if not on)
        if rest - rest != 0.0:
            return None
        self.set_limits(u)
        return f"u = {before} ({why}: {self.text(v)}) clipped to the limit in v's direction, u = {u.tolist()}"

    @property
    def export_data(self) -> dict[str, object]:
        """What the exported C step needs for the same decision: ``function`` (:func:`flat_input_at_limits`),
        ``u_lo``, ``u_hi``, ``u_rest`` (the other inputs before any applied input) and ``span_tol``, each (nu,)."""
        return {"function": self.function, "u_lo": np.asarray(self.u_lo, dtype=float).copy(),
                "u_hi": np.asarray(self.u_hi, dtype=float).copy(), "u_rest": self._u_rest.copy(),
                "span_tol": np.array(self._span_tol, dtype=float)}

    def text(self, v: np.ndarray) -> str:
        """Why the last :meth:`beyond` set its inputs: each asked v_i against what its input reaches."""
        res, names = self._fn.res, self.input_names
        vn = self.v_names
        return "; ".join(
            f"{vn[i]} = {float(v[i]):.6g} is beyond the {float(res['v_lo'][i]):.6g} .. {float(res['v_hi'][i]):.6g} "
            f"that {names[i]} gives over its limits {float(self.u_lo[i]):g} .. {float(self.u_hi[i]):g} here"
            for i, on in enumerate(self.sat_mask) if on)

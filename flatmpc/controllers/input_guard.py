"""The applied input of a flat controller: clipping to the input limits, the decoupling check, the safe input.

Call contract
-------------
* :class:`InputGuard` clips an applied u to the input limits (logging a ``"clip"`` event when it
  acts) and checks the decoupling matrix's conditioning before the input map is trusted
  (``"singular"`` events, or :class:`~flatmpc.errors.SingularityError` outside a closed loop);
  where the input map cannot be used, :meth:`InputGuard.target_law` gives the safe input toward
  the controller's current target (the plant's LQR about the reference at t), or the last applied
  input where the plan asks away from that target; :meth:`InputGuard.regular_side` the input map's
  own request just off the singular set (a start on it, where no linear law moves the plant).
* :attr:`InputGuard.reach` (:class:`~flatmpc.controllers.input_reach.InputReach`, None without two
  finite limits on some input) decides, where the input map returned no u, which inputs the flat
  input v asks beyond their limits, and puts those on the limit in v's direction (an input whose
  range moves its v by no more than ``singular_tol * decoupling_box_max`` times the range's width:
  none, it does not act there).

The decoupling check on the hot path
------------------------------------
``B = dv/du`` (nu x nu) is *singular* at (x, u, dbar) iff its measure (``|B|`` for one input, the
smallest singular value otherwise) is not ``> singular_tol * decoupling_box_max`` or is not
finite (for one input at a finite (x, u), ``|B| = inf`` is a vertical tangent, du/dv = 0:
:meth:`InputGuard.vertical_tangent` tells it apart for a caller that applies the input map's u).
:meth:`InputGuard.singular` decides this with one call of a generated CasADi Function
through :class:`~flatmpc.compiled.fast.FastFunction` (compiled C or CasADi's buffer mode,
``fast_mode``), whose input buffers are written in place (no per-call arrays), and a screening
quantity computed in the same call:

* nu = 1: ``|B|``, which *is* the measure (no numpy at all);
* 2 <= nu <= ``SCREEN_MAX_NU`` (4): the lower bound ``sigma_min >= |det B| / ||B||_F^(nu-1)``
  (``|det B| = prod sigma_i <= sigma_min sigma_max^(nu-1)`` and ``sigma_max <= ||B||_F``), with
  B itself as a second output. A bound above the tolerance proves the point regular (no SVD);
  otherwise (rare: near the singular set, or where the bound is loose) B's smallest singular
  value is computed exactly with ``numpy.linalg.svd`` from the same call's output;
* nu > ``SCREEN_MAX_NU``: no screening (a symbolic determinant grows as nu!); B comes from the
  FastFunction and numpy's SVD decides every call.

The decision is the exact one (the bound only skips SVDs whose answer it already knows), and
:meth:`InputGuard.measure` always returns the exact value.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from flatmpc.compiled.fast import FastFunction, FastMode
from flatmpc.controllers.base import ControllerEvent
from flatmpc.controllers.input_reach import InputReach
from flatmpc.errors import SingularityError
from flatmpc.flatness.maps import FlatnessMaps
from flatmpc.system import FlatSystem

__all__ = ["CLIP_REL_TOL", "NUDGE_REL", "SCREEN_MAX_NU", "InputGuard", "decoupling_screen"]

CLIP_REL_TOL = 1e-9
"""Overshoot of an input limit, relative to the limit span, that :meth:`InputGuard.clip` treats as rounding."""

_INF = float("inf")

SCREEN_MAX_NU = 4
"""Largest number of inputs for which the decoupling check screens with ``|det B| / ||B||_F^(nu-1)``."""

NUDGE_REL = 1e-6
"""How far :meth:`InputGuard.regular_side` moves one state off the singular set, relative to its range's width."""


def decoupling_screen(decoupling: ca.Function) -> ca.Function:
    """The decoupling check's Function (module docstring, "The decoupling check on the hot path").

    Parameters
    ----------
    decoupling : casadi.Function
        ``decoupling(x, u, dbar, p) -> Bdec`` (nu x nu), as in :class:`~flatmpc.flatness.maps.FlatnessMaps`.

    Returns
    -------
    casadi.Function
        ``(x, u, dbar, p) -> screen`` for nu = 1 (``|B|``); ``-> (screen, B)`` for
        ``2 <= nu <= SCREEN_MAX_NU`` (``screen = |det B| / ||B||_F^(nu-1)``, a lower bound of
        sigma_min, same unit as B); ``-> B`` for larger nu.
    """
    sym = ca.SX.sym if decoupling.is_a("SXFunction") else ca.MX.sym
    ins = [sym(decoupling.name_in(i), *decoupling.size_in(i)) for i in range(decoupling.n_in())]
    B = decoupling.call(ins)[0]
    nu = int(B.size1())
    name = f"{decoupling.name()}_screen"
    if nu == 1:
        return ca.Function(name, ins, [ca.fabs(B)], decoupling.name_in(), ["screen"])
    if nu > SCREEN_MAX_NU:
        return ca.Function(name, ins, [B], decoupling.name_in(), ["B"])
    screen = ca.fabs(ca.det(B)) / ca.norm_fro(B) ** (nu - 1)
    return ca.Function(name, ins, [screen, B], decoupling.name_in(), ["screen", "B"])


class InputGuard:
    """Applied-input clipping and the decoupling check of one controller (module docstring).

    Parameters
    ----------
    system : FlatSystem
        The system.
    maps : FlatnessMaps or None
        Its maps (None: no decoupling check, e.g. for controllers that do not use the input map).
    u_lo, u_hi : numpy.ndarray, shape (nu,), or None
        Input limits (None: no clipping).
    name : str
        The controller's name, for messages.
    p : numpy.ndarray, optional
        Parameters (default ``system.p_default``).
    solver_slack : float or numpy.ndarray, shape (nu,)
        How far [unit(u)] a solver itself may end outside a limit it holds (IPOPT relaxes every
        bound by ``bound_relax_factor`` times max(1, |scaled bound|)); overshoots within it are not
        clips either.
    fast_mode : {"auto", "buffer", "compiled"}
        How the decoupling check is evaluated (:class:`~flatmpc.compiled.fast.FastFunction`);
        the parameters ``p`` are written into its buffer once, here.
    """

    def __init__(self, system: FlatSystem, maps: FlatnessMaps | None, u_lo: np.ndarray | None,
                 u_hi: np.ndarray | None, name: str, p: np.ndarray | None = None,
                 solver_slack: float | np.ndarray = 0.0, *, fast_mode: FastMode = "auto") -> None:
        self.name = name
        self.u_lo = None if u_lo is None else np.asarray(u_lo, dtype=float).reshape(system.nu)
        self.u_hi = None if u_hi is None else np.asarray(u_hi, dtype=float).reshape(system.nu)
        self.active = self.u_lo is not None and bool(np.any(np.isfinite(self.u_lo)) or np.any(np.isfinite(self.u_hi)))
        if self.active:  # overshoots up to this are rounding, clipped without an event
            lo, hi = self.u_lo, self.u_hi
            mag = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(hi), np.abs(hi), 0.0))
            span = np.where(np.isfinite(hi - lo), hi - lo, np.maximum(mag, 1.0))
            self.clip_tol = (CLIP_REL_TOL * span + 8.0 * np.spacing(np.maximum(mag, 1.0))
                             + np.broadcast_to(np.asarray(solver_slack, dtype=float), mag.shape))
            # the per-step test on Python floats (a few inputs: ~1 us, where four numpy reductions take ~15 us)
            self._bounds = tuple(zip(lo.tolist(), hi.tolist(), (lo - self.clip_tol).tolist(),
                                     (hi + self.clip_tol).tolist(), strict=True))
        self.p = system.p_default if p is None else np.asarray(p, dtype=float)
        self.system = system
        self.maps = maps
        self.n_clipped = 0
        self.n_singular = 0
        self._check = None
        self._fast: FastFunction | None = None
        if maps is not None and maps.decoupling is not None and maps.verification.decoupling_varies:
            self._check = maps.decoupling
            self._tol = maps.verification.singular_tol * maps.verification.decoupling_box_max
            self._screen_fn = decoupling_screen(maps.decoupling)
            self._fast = ff = FastFunction(self._screen_fn, fast_mode)
            ff.arg["p"][:] = self.p
            self._ax, self._au, self._ad = ff.arg["x"], ff.arg["u"], ff.arg["dbar"]
            self._nb = self._ad.size
            self._screen = ff.res.get("screen")
            self._B = ff.res.get("B")
            self._nu1 = self._B is None  # one input: the screen is |B|, the measure itself
            self._screened = self._screen is not None
            # the current target's state and input, for the plant law at a singular point
            zs, vs = ca.MX.sym("z", maps.from_flat.size1_in(0)), ca.MX.sym("v", system.nu)
            ds, ps = ca.MX.sym("dbar", maps.from_flat.size1_in(1)), ca.MX.sym("p", system.n_p)
            xr = maps.from_flat(zs, ds, ps)
            self._target = tf = FastFunction(
                ca.Function("target_state_input", [zs, vs, ds, ps], [xr, maps.input_map(xr, vs, ds, ps)],
                            ["z", "v", "dbar", "p"], ["x", "u"]), "buffer")
            tf.arg["p"][:] = self.p
            self._tz, self._tv, self._td = tf.arg["z"], tf.arg["v"], tf.arg["dbar"]
            self._tx, self._tu = tf.res["x"], tf.res["u"]
            self._off: FastFunction | None = None  # regular_side's input map and screen, built on first use
        self.reach: InputReach | None = None  # InputReach: precomputed where an input has two finite limits
        if maps is not None and self.active and np.any(np.isfinite(self.u_lo) & np.isfinite(self.u_hi)):
            # an input acts on v where its mean gain over the limits exceeds the decoupling's singular tolerance
            self.reach = InputReach(system, maps, self.u_lo, self.u_hi, self.p,
                                    self._tol if self._check is not None else 0.0)

    def _off_function(self) -> FastFunction:
        """``(x, v, dbar, p) -> (u, screen)``: the input map and the decoupling screen at its u (buffer mode:
        the rare path of a start on the singular set compiles nothing)."""
        if self._off is None:
            m, s = self.maps, self.system
            xs, vs = ca.MX.sym("x", s.nx), ca.MX.sym("v", s.nu)
            ds, ps = ca.MX.sym("dbar", m.input_map.size1_in(2)), ca.MX.sym("p", s.n_p)
            u = m.input_map(xs, vs, ds, ps)
            scr = self._screen_fn(xs, u, ds[: self._nb], ps)
            scr = scr[0] if isinstance(scr, (list, tuple)) else scr
            if self._screen is None:  # nu > SCREEN_MAX_NU: no screen; the exact measure below
                scr = ca.MX.zeros(1)
            self._off = ff = FastFunction(ca.Function("input_map_off_singular", [xs, vs, ds, ps], [u, scr],
                                                      ["x", "v", "dbar", "p"], ["u", "screen"]), "buffer")
            ff.arg["p"][:] = self.p
            lo, hi = (np.array([sig.range[j] for sig in s.states], dtype=float) for j in (0, 1))
            self._nudge = NUDGE_REL * np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)
        return self._off

    def regular_side(self, x: np.ndarray, v: np.ndarray, dbar: np.ndarray, out: np.ndarray) -> int:
        """The input map's request just off the singular set, where x is on it: the safe input of a start there.

        On the singular set the input map is 0/0 or infinite, and a linear law about a point of that set
        (the plant's LQR) may not move the plant at all (a propeller at rest: its thrust has no first-order
        effect). One state at a time is moved by ``+-NUDGE_REL`` of its range's width (``Signal.range``);
        of the moved points where the input map is finite and the decoupling regular, the most regular one
        (the largest screen; the first of equals) gives ``u = input_map(x + dx, v, dbar)``: the flat law's
        own request from just beside the set, near it large, so the caller clips it to the limits. Only with
        finite limits on every input (without them that request is unbounded) and a decoupling that varies.

        Parameters
        ----------
        x : numpy.ndarray, shape (nx,)
            The measured state [unit(x)], on the singular set.
        v : numpy.ndarray, shape (nu,)
            The flat law's input [unit(v)] (the plan's first move).
        dbar : numpy.ndarray, shape (>= n_dbar,)
            The disturbance and its derivatives now.
        out : numpy.ndarray, shape (nu,)
            The request [unit(u)], not clipped (untouched when the result is 0).

        Returns
        -------
        int
            1 + the index of the moved state, or 0: no finite limits, no check, v not finite, or no
            moved point regular.
        """
        if (self._check is None or not self.active or not (np.all(np.isfinite(self.u_lo))
                                                          and np.all(np.isfinite(self.u_hi)))
                or not np.all(np.isfinite(v)) or not np.all(np.isfinite(x))):
            return 0
        ff = self._off_function()
        ax, res_u, res_s = ff.arg["x"], ff.res["u"], ff.res["screen"]
        ff.arg["v"][:] = v
        ff.arg["dbar"][:] = dbar[: ff.arg["dbar"].size]
        best, best_screen = 0, -_INF
        for i in range(x.size):
            for sign in (1.0, -1.0):
                ax[:] = x
                ax[i] += sign * self._nudge[i]
                ff()
                if not np.all(np.isfinite(res_u)):
                    continue
                scr = float(res_s[0]) if self._screen is not None else self.measure(ax, res_u, dbar)
                if self._tol < scr < _INF and scr > best_screen:
                    best, best_screen = i + 1, scr
                    out[:] = res_u
        return best

    def screen_expression(self, x: ca.SX | ca.MX, u: ca.SX | ca.MX, dbar: ca.SX | ca.MX,
                          p: ca.SX | ca.MX) -> ca.SX | ca.MX | None:
        """The screening bound at symbolic (x, u, dbar, p), for a controller's own compiled step.

        None when there is nothing to check or no screen (nu > ``SCREEN_MAX_NU``). A value
        ``regular_above < screen < inf`` proves the point regular (:meth:`singular` is False there
        and need not be called); any other value leaves the decision to :meth:`singular`.
        """
        if self._check is None or not self._screened:
            return None
        return self._screen_fn(x, u, dbar[: self._nb], p)[0]

    @property
    def regular_above(self) -> float:
        """The singular tolerance: a screen above it (and finite) proves the point regular."""
        return float(self._tol) if self._check is not None else -_INF

    @property
    def fast_mode(self) -> str | None:
        """The decoupling check's evaluation path ("compiled" or "buffer"; None: no check)."""
        return None if self._fast is None else self._fast.mode

    def _eval(self, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> None:
        """Evaluate the check's Function at (x, u, dbar) into its output buffers."""
        self._ax[:] = x
        self._au[:] = u
        if self._nb:
            self._ad[:] = dbar[: self._nb]
        self._fast()  # type: ignore[misc]

    def _exact(self) -> float:
        """The exact measure from the last evaluation's output buffers."""
        if self._nu1:
            return float(self._screen[0])  # type: ignore[index]
        B = self._B
        return float(np.linalg.svd(B, compute_uv=False)[-1]) if np.all(np.isfinite(B)) else 0.0  # type: ignore[arg-type]

    def reset(self) -> None:
        """Zero the counters."""
        self.n_clipped = 0
        self.n_singular = 0

    def clip(self, u: np.ndarray, events: list[ControllerEvent], step: int, t: float, kind: str = "clip") -> bool:
        """Clip u in place to the input limits; log a ``kind`` event when it acts. True when it acted.

        ``kind`` is ``"clip"`` (an optimizer's input corrected after the input map) or
        ``"saturated"`` (a control law saturated at its limits, DF-FF). An overshoot within
        ``clip_tol`` (``CLIP_REL_TOL`` of the limit span plus 8 ulps of the limit) is rounding of
        a solution on the limit: clipped silently, no event, False.
        """
        if not self.active:
            return False
        before = u.tolist()
        outside = beyond = False
        for v, (a, b, a_tol, b_tol) in zip(before, self._bounds, strict=True):
            if v < a or v > b:  # a nan is neither: left to the caller's finiteness check
                outside = True
                beyond = beyond or v < a_tol or v > b_tol
        if outside:
            u[:] = [min(max(v, a), b) for v, (a, b, _, _) in zip(before, self._bounds, strict=True)]
            if not beyond:
                return False
            self.n_clipped += 1
            if kind == "saturated":
                msg = f"u = {before} saturated to {u.tolist()}"
            else:
                lo, hi = self.u_lo.tolist(), self.u_hi.tolist()  # type: ignore[union-attr]
                msg = f"u = {before} clipped to {u.tolist()} (limits {lo} .. {hi})"
            events.append(ControllerEvent(step, float(t), kind, msg))
            return True
        return False

    def safe_input(self, last_u: np.ndarray | None) -> np.ndarray:
        """A finite input inside the limits: the last applied one, else 0 clipped into the limits."""
        nu = self.system.nu
        u = np.zeros(nu) if last_u is None or not np.all(np.isfinite(last_u)) else np.array(last_u, dtype=float)
        if self.active:
            np.clip(u, self.u_lo, self.u_hi, out=u)
        return u

    def target_law(self, x: np.ndarray, z_ref: np.ndarray, v_ref: np.ndarray, dbar: np.ndarray,
                   K_x: np.ndarray | None, out: np.ndarray, u_last: np.ndarray | None = None) -> str:
        """The safe input where the input map is singular or not finite, toward the current target.

        The plant's LQR law about the target the controller tracks at this step,
        ``u = u_ref - K_x (x - x_ref)`` with ``x_ref = from_flat(z_ref, dbar)`` and ``u_ref =
        input_map(x_ref, v_ref, dbar)`` (the reference at t, or the operating point at rest
        without one), so a setpoint that moved since t = 0 moves the fallback's target with it.
        Where the input map's own request (``out`` on entry) is finite and points away from that
        law relative to the last applied input, ``(u - u_last) . (request - u_last) <= 0``, the
        plan is heading elsewhere (a setpoint step the horizon already sees, a coast the plan
        keeps): the last applied input, which does not fight it. Near the singular set the
        request's size is meaningless, its direction is still the plan's.

        Parameters
        ----------
        x : numpy.ndarray, shape (nx,)
            The measured state [unit(x)].
        z_ref : numpy.ndarray, shape (nz,)
            The flat coordinates of the target [unit(z)].
        v_ref : numpy.ndarray, shape (nu,)
            The target's flat input [unit(v)].
        dbar : numpy.ndarray, shape (>= n_dbar,)
            The disturbance and its derivatives now.
        K_x : numpy.ndarray, shape (nu, nx), or None
            The plant's LQR gain [unit(u) per unit(x)] (a linearization at the operating point).
        out : numpy.ndarray, shape (nu,)
            In: the input map's request at x [unit(u)] (may be non-finite). Out: the safe input
            [unit(u)], not yet clipped, unless the result is ``""``.
        u_last : numpy.ndarray, shape (nu,), optional
            The last applied input [unit(u)] (None before the first step).

        Returns
        -------
        str
            ``"target"`` (the law about the target), ``"last"`` (the last applied input clipped
            to the limits), or ``""`` with ``out`` untouched: no decoupling check, no gain, or a
            target whose state or input is not finite (a target on the singular set itself).
        """
        if self._check is None or K_x is None:
            return ""
        self._tz[:] = z_ref
        self._tv[:] = v_ref
        if self._td.size:
            self._td[:] = dbar[: self._td.size]
        try:
            self._target()
        except RuntimeError:  # a rootfinder state map that found no state for the target
            return ""
        xr, ur = self._tx, self._tu
        u = ur - K_x @ (x - xr)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(xr))):
            return ""
        if (u_last is not None and np.all(np.isfinite(u_last)) and np.all(np.isfinite(out))
                and float(np.dot(u - u_last, out - u_last)) <= 0.0):
            out[:] = self.safe_input(u_last)
            return "last"
        out[:] = u
        return "target"

    def measure(self, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> float:
        """|det| (one input) or the smallest singular value of the decoupling matrix at (x, u, dbar).

        inf when the decoupling matrix does not vary (nothing to check).
        """
        if self._check is None:
            return float("inf")
        self._eval(x, u, dbar)
        return self._exact()

    def screen(self, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> float:
        """The screening lower bound of :meth:`measure` (module docstring; inf without a check).

        ``|B|`` for one input (equal to the measure), ``|det B| / ||B||_F^(nu-1)`` for
        2 <= nu <= ``SCREEN_MAX_NU``, and the exact measure for larger nu (no screening).
        """
        if self._check is None:
            return float("inf")
        self._eval(x, u, dbar)
        return float(self._screen[0]) if self._screened else self._exact()  # type: ignore[index]

    def singular(self, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> bool:
        """True when the decoupling matrix is within the derivation's singular tolerance (or not finite).

        One FastFunction call; the SVD runs only when the screening bound does not prove the point
        regular (module docstring). A u outside the limits by rounding alone (within ``clip_tol``, which
        :meth:`clip` removes silently) is judged where it will be applied, on the limit: a valve's
        opening of -1e-23 is not outside a square root's domain.
        """
        if self._check is None:
            return False
        self._ax[:] = x
        self._au[:] = u
        if self._nb:
            self._ad[:] = dbar[: self._nb]
        self._fast()  # type: ignore[misc]
        if self._screened and self._tol < self._screen[0] < _INF:  # type: ignore[index]
            return False  # the regular point: one call, one comparison
        if not self._decide():
            return False
        if not self.active:
            return True
        rounded = False
        for i, (ui, (a, b, a_tol, b_tol)) in enumerate(zip(u.tolist(), self._bounds, strict=True)):
            if a_tol <= ui < a or b < ui <= b_tol:
                self._au[i] = a if ui < a else b
                rounded = True
        if not rounded:
            return True
        self._fast()  # type: ignore[misc]
        return self._decide()

    def _decide(self) -> bool:
        """:meth:`singular`'s decision from the check's output buffers (its Function evaluated)."""
        if self._screened:
            if self._tol < self._screen[0] < _INF:  # type: ignore[index]
                return False
            if self._nu1:  # the screen is the measure: at or below the tolerance, or not finite
                return True
        return not self._exact() > self._tol

    def vertical_tangent(self) -> bool:
        """Whether the last :meth:`singular` that returned True saw one input with ``|dv/du| = inf`` at a finite
        (x, u): a vertical tangent (a square-root valve at 0), where du/dv = 0 and the input map's u is its own
        value, not undefined. (:meth:`singular` counts it singular: a v-parametrized NLP's derivatives are not
        finite there; an applied u from the input map is.)"""
        if self._check is None or not self._nu1 or not self._screen[0] == _INF:  # type: ignore[index]
            return False
        s = sum(self._ax.tolist()) + sum(self._au.tolist())
        return s - s == 0.0

    def require_regular(self, x: np.ndarray, u: np.ndarray, dbar: np.ndarray) -> None:
        """Raise SingularityError when (x, u, dbar) is near the singular set (outside a closed loop)."""
        if self.singular(x, u, dbar):
            names = self.system.state_names + self.system.input_names
            point = dict(zip(names, [*map(float, x), *map(float, u)], strict=True))
            raise SingularityError(
                f"{self.name}: the decoupling matrix dy^(r)/du is singular at {point} (|.| = "
                f"{self.measure(x, u, dbar):.3g} <= {self._tol:.3g}, the derivation's tolerance); the input map "
                "is not defined there. Start away from the singular set (flatmpc derive reports it) or choose "
                "another flat output.",
                point, self.measure(x, u, dbar),
            )

    def event_singular(self, events: list[ControllerEvent], step: int, t: float, x: Sequence[float]) -> None:
        """Log a ``"singular"`` event (closed loop: the caller applies its safe fallback)."""
        self.n_singular += 1
        events.append(ControllerEvent(step, float(t), "singular",
                                      f"decoupling matrix near singular at x = {list(map(float, x))}; applied the "
                                      "safe fallback input"))

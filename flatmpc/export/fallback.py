"""What the exported step with QP rows needs for MPC-DF's fallback and input safety, read from a controller.

Call contract
-------------
``fallback_data(controller) -> dict`` reads a constructed MPC-DF controller with rows (linear or nonlinear
state map) once, for :mod:`flatmpc.cgen.render_rows` (the C in ``templates/fallback.c.in``), the data of the
Python controller's own failure paths (:mod:`flatmpc.controllers.mpc_df.apply`, its ``FallbackLaws`` and
``InputGuard``)::

    run_max     int            shifted previous plans in a row at most, min(3, Np - 1)
    box         bool           the shifted plan only inside the maps' verified box (the Python step records
                               its state for that test on the nonlinear-map path, ``state.x_step``; the
                               linear-map step does not, so its fallback never tests the box)
    x_lo, x_hi  (nx,)          that box [unit(x)]
    K_z         (nu, nx) or (0,)  the flat chain's LQR gain (empty: none) [unit(v) per unit(z)]
    z_eq        (nx,)          the operating point's flat coordinates (a target that is not finite: this)
    z_t0, v_t0  (nx,), (nu,)   the flat law's target at t = 0 (``_fallback_target(0)``: a constant
                               reference's, or the operating point at rest); a reference that moves sets
                               it per step at run time (``<tag>_set_fallback_target``)
    K_x         (nu, nx) or (0,)  the plant's LQR gain at the operating point (empty: none)
    x_eq, u_eq  (nx,), (nu,)   that operating point
    check       int            the decoupling check: 0 none, 1 the screen is the measure (one input),
                               2 the screen, else the smallest singular value of ``decoupling``
    tol         float          the singular tolerance (``InputGuard.regular_above``; 0 without a check)
    decoupling  casadi.Function or None  ``(x, u, dbar, p) -> B`` (nu, nu), for check 2 and for ``round``
    round       bool           a singular point's u outside the input limits by rounding alone is judged again
                               on the limit (``InputGuard.singular``: a check and input limits)
    u_lo, u_hi  (nu,)          with ``round``: the input limits [unit(u)] (infinite: none)
    tol_lo, tol_hi (nu,)       with ``round``: those limits widened by the guard's ``clip_tol`` [unit(u)]
    reach       dict or None   ``InputGuard.reach``'s data (:attr:`~flatmpc.controllers.input_reach.InputReach.
                               export_data`: ``function``, ``u_lo``, ``u_hi``, ``u_rest``, ``span_tol``), None
                               without an input with two finite limits

``fallback_notes(controller)`` are the Python behaviours the exported C still does not reproduce (printed by
``flatmpc export``). ``fallback_target(controller, t)`` is the flat law's target at t, (nx + nu,), what a
recording stores per step for a reference that moves.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flatmpc.controllers.mpc_df.extraction_rows import reference_moves
from flatmpc.errors import ConfigurationError

__all__ = ["fallback_data", "fallback_notes", "fallback_target"]


def _vec(a: Any, n: int) -> np.ndarray:
    return np.asarray(a, dtype=float).reshape(n).copy()


def fallback_target(c: Any, t: float) -> np.ndarray:
    """``[z_ref(t); v_ref(t)]`` of the controller's flat fallback law (its ``_fallback_target``), (nx + nu,)."""
    z, v = c._fallback_target(float(t))
    return np.concatenate([_vec(z, c.nx), _vec(v, c.nu)])


def fallback_data(c: Any) -> dict[str, Any]:
    """The fallback's data of controller ``c`` (module docstring).

    Raises
    ------
    ConfigurationError
        The decoupling check reads more disturbance entries than the step has.
    """
    nx, nu = c.nx, c.nu
    laws, guard = c._laws, c._guard
    target = fallback_target(c, 0.0)
    out: dict[str, Any] = {
        "run_max": int(min(3, c.Np - 1)), "box": not c.linear,
        "x_lo": _vec(np.broadcast_to(c._x_lo, (nx,)), nx), "x_hi": _vec(np.broadcast_to(c._x_hi, (nx,)), nx),
        "K_z": np.zeros(0) if laws.K_z is None else np.asarray(laws.K_z, dtype=float).reshape(nu, nx).copy(),
        "z_eq": _vec(c._z_eq, nx), "z_t0": target[:nx], "v_t0": target[nx:],
        "K_x": np.zeros(0) if laws.K_x is None else np.asarray(laws.K_x, dtype=float).reshape(nu, nx).copy(),
        "x_eq": _vec(laws.x_eq, nx), "u_eq": _vec(laws.u_eq, nu), "check": 0, "tol": 0.0, "decoupling": None,
        "round": False, "reach": None,
    }
    if guard._check is not None:
        out["tol"] = float(guard.regular_above)
        out["check"] = 1 if guard._nu1 else 2
        out["round"] = bool(guard.active)
        if not guard._nu1 or out["round"]:
            out["decoupling"] = _covered(guard._check, c.n_dbar, "the decoupling matrix")
        if out["round"]:
            lo, hi, tol_lo, tol_hi = (np.array(b, dtype=float) for b in zip(*guard._bounds, strict=True))
            out.update(u_lo=lo, u_hi=hi, tol_lo=tol_lo, tol_hi=tol_hi)
    if guard.reach is not None:
        reach = dict(guard.reach.export_data)
        _covered(reach["function"], c.n_dbar, "the flat input")
        out["reach"] = reach
    return out


def _covered(fn: Any, n_dbar: int, what: str) -> Any:
    """``fn`` (``(x, u, dbar, p) -> ...``) after checking the step's n_dbar disturbance entries cover its dbar."""
    nb = int(fn.size1_in(2) * fn.size2_in(2))
    if nb > n_dbar:
        raise ConfigurationError(
            f"export: {what} reads {nb} disturbance entries, the step has {n_dbar}; export a controller whose "
            "disturbance model covers the input map's (disturbance_model='preview' or the model's dbar orders).")
    return fn


def fallback_notes(c: Any) -> tuple[str, ...]:
    """The Python behaviours the exported C step with rows does not reproduce (module docstring)."""
    notes: tuple[str, ...] = ()
    if reference_moves(c):
        notes += ("a reference that moves: the C's flat fallback law aims at the target the caller sets with "
                  "<tag>_set_fallback_target (the reference at t); the C test harness replays without it (the "
                  "target at t = 0), so it may differ from the Python controller on fallback steps that apply "
                  "that law",)
    if c._guard._check is not None and c._laws.K_x is not None:
        notes += ("where the input map is singular or its u not finite, the Python controller applies the plant's "
                  "LQR law about the current target (x_ref = from_flat(z_ref, dbar)) and holds the last input where "
                  "the input map's request points away from that law; the C applies the law at the operating point "
                  "(the same u where the target is the operating point at dbar = 0 and the request points toward it)",)
    return notes

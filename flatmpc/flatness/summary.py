"""Readable text summary of :class:`~flatmpc.flatness.maps.FlatnessMaps` (``print(maps)``)."""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from flatmpc.errors import FlatMPCError
from flatmpc.flatness.sampling import sobol_points

if TYPE_CHECKING:
    from flatmpc.flatness.maps import FlatnessMaps

__all__ = ["render_summary"]

_MAX_EXPR = 400


# CasADi prints a structural zero (an entry a sparse matrix does not store) as the token "00"
_STRUCTURAL_ZERO = re.compile(r"(?<![\w.@])00(?![\w.])")


def _expr(e: ca.SX) -> str:
    """One expression (or matrix of them) on one line, cut at ``_MAX_EXPR`` characters; structural zeros as 0."""
    s = str(ca.simplify(e)).replace("\n", " ")
    if e.nnz() < e.numel():
        s = _STRUCTURAL_ZERO.sub("0", s)
    return s if len(s) <= _MAX_EXPR else s[: _MAX_EXPR - 5] + " ..."


def _held_at(maps: FlatnessMaps, names: tuple[str, ...]) -> str:
    """Where the expressions hold the cancelled signals: their box centre, a constant that shows in them.

    The derivation fixes a signal that cancels at the centre of the verification box (the signals'
    own ranges unless derive_flatness was given a box); any other value gives the same expressions'
    values, so the constant it leaves in them is that signal's, not a parameter of the model.
    """
    sys_ = maps.system
    ranges = {s.name: s.range for s in (*sys_.states, *sys_.inputs)}
    centre = {n: 0.5 * (float(ranges[n][0]) + float(ranges[n][1])) for n in names if n in ranges}
    if not any(centre.values()):  # held at 0: the terms drop out and leave no constant
        return ""
    held = ", ".join(f"{n} = {c:.6g}" for n, c in centre.items())
    where = "the centre of its range" if len(centre) == 1 else "the centres of their ranges"
    return (f"; the expressions below take {held}, {where} (a constant there may come from it; any other value "
            "gives the same values)")


def _matrix(M: np.ndarray, indent: str) -> str:
    """M printed to 6 digits; entries below 1e-12 of their row's largest magnitude printed as 0 (the
    rounding of a numerical linearization, where the exact entry is 0)."""
    M = np.array(M, dtype=float, copy=True)
    if M.ndim == 2 and M.size:
        scale = np.max(np.abs(np.where(np.isfinite(M), M, 0.0)), axis=1, keepdims=True)
        M[np.abs(M) <= 1e-12 * scale] = 0.0
    txt = np.array2string(M, precision=6, suppress_small=False, max_line_width=110)
    return "\n".join(indent + line for line in txt.splitlines())


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Swallow what CasADi's C++ code writes to file descriptor 2 (e.g. "NaN detected" warnings)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):  # no real stderr (captured): nothing to redirect
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)


def _operating_points(maps: FlatnessMaps, x_op: np.ndarray | None, x_op_label: str) -> list[tuple[np.ndarray, str]]:
    """Where the state map may be linearized, in order of preference."""
    sys_ = maps.system
    out = []
    if x_op is not None:
        out.append((np.asarray(x_op, dtype=float).reshape(-1), x_op_label or "the given operating point"))
    centre = np.array([0.5 * (float(s.range[0]) + float(s.range[1])) for s in sys_.states])
    out.append((centre, "the centre of the verification box"))
    out.append((np.zeros(sys_.nx), "x = 0"))
    return out


def _state_map_linearization(maps: FlatnessMaps, x_op: np.ndarray | None, x_op_label: str
                             ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(x, dx/dz, where) at the first operating point where the state map is finite and returns to x."""
    d0 = np.zeros(maps.n_dbar)
    for x, where in _operating_points(maps, x_op, x_op_label):
        try:
            with _quiet_stderr():
                z = np.array(maps.to_flat(x, d0, maps.system.p_default), dtype=float).reshape(-1)
                x_back, S, _ = maps.linearize_state_map(z, d0)
        except (RuntimeError, FlatMPCError):  # no state there (a point outside the maps' domain): the next one
            continue
        S, x_back = np.asarray(S, dtype=float), np.asarray(x_back, dtype=float).reshape(-1)
        width = np.array([float(s.range[1]) - float(s.range[0]) for s in maps.system.states])
        # a singular point: NaN, or the map does not return to x (Newton stalls next to it)
        if (np.all(np.isfinite(z)) and np.all(np.isfinite(S))
                and np.all(np.abs(x_back - x) <= 1e-6 * (1.0 + np.abs(x) + np.where(np.isfinite(width), width, 0)))):
            return x, S, where
    return None


def _z_spans(maps: FlatnessMaps, n: int = 256, seed: int = 0) -> np.ndarray:
    """Each flat coordinate's span over Sobol points of the states' ranges (dbar = 0, default p), shape (nz,).

    The natural scale of z_j [its unit]; where the span is zero or not finite (to_flat undefined on
    the whole box), the largest finite ``|z_j|`` found, else 1.
    """
    sys_ = maps.system
    names = sys_.state_names
    X = sobol_points(names, {s.name: (float(s.range[0]), float(s.range[1])) for s in sys_.states}, n, seed)
    P = np.tile(np.asarray(sys_.p_default, dtype=float)[:, None], (1, n))
    with _quiet_stderr(), np.errstate(invalid="ignore"):
        Z = np.asarray(maps.to_flat.map(n)(X, np.zeros((maps.n_dbar, n)), P), dtype=float).reshape(-1, n)
    spans = np.ones(Z.shape[0])
    for j, row in enumerate(Z):
        ok = row[np.isfinite(row)]
        if ok.size and np.ptp(ok) > 0:
            spans[j] = float(np.ptp(ok))
        elif ok.size and np.max(np.abs(ok)) > 0:
            spans[j] = float(np.max(np.abs(ok)))
    return spans


def _conditioning(maps: FlatnessMaps, x: np.ndarray, S: np.ndarray) -> tuple[float, float]:
    """cond(dx/dz) raw and with rows per the states' range widths, columns per the z spans (:func:`_z_spans`).

    The scaled number is unit-free: ``cond(diag(1/w_x) S diag(span_z))``, each x_i measured in its
    range width (``1 + |x_i|`` for an unbounded one) and each z_j in its span over the box.
    """
    width = np.array([float(s.range[1]) - float(s.range[0]) for s in maps.system.states])
    width = np.where(np.isfinite(width) & (width > 0), width, 1.0 + np.abs(x))
    scaled = S * _z_spans(maps)[None, :] / width[:, None]
    return float(np.linalg.cond(S)), float(np.linalg.cond(scaled))


def _conditioning_lines(maps: FlatnessMaps, x: np.ndarray, S: np.ndarray) -> list[str]:
    """What the summary says of dx/dz's condition number: nothing when it is small in units and scaled.

    Judged scaled by the signals' ranges (:func:`_conditioning`): beyond ``1/sqrt(eps)`` to_flat's
    Jacobian is singular to rounding; a large number in the signals' units alone comes from the units.
    """
    raw, scaled = _conditioning(maps, x, S)
    limit = 1.0 / math.sqrt(np.finfo(float).eps)
    both = (f"cond(dx/dz) = {raw:.3g} in the signals' units, {scaled:.3g} with each x_i per its range width and "
            "each z_j per its span over the box")
    if not scaled < limit:
        return [f"  ({both}: to_flat's Jacobian is singular to rounding at this point, so these entries are "
                "rounding's; the state map is not differentiable here and a law linearized here has unbounded gains)"]
    if not raw < limit:
        return [f"  ({both}: well conditioned; the large number comes from the units)"]
    return []


def render_summary(maps: FlatnessMaps, x_op: np.ndarray | None = None, x_op_label: str = "") -> str:
    """The summary text: relative degrees, dbar, flat coordinates, state and input maps, checks.

    A nonlinear state map is shown linearized at ``x_op`` (e.g. the scenario's initial state,
    described by ``x_op_label``), else at the centre of the verification box, else at x = 0:
    the first of them where the maps are finite; the text says which. CasADi's own warnings
    while trying (NaN at a singular point) are not printed. Its condition number is judged with
    each state per its range width and each z_j per its span over the box (both numbers are
    printed when either is beyond ``1/sqrt(eps)``). Structural zeros of a matrix print as 0.
    """
    sys_ = maps.system
    lines: list[str] = []
    title = f"flatness maps of {sys_.name!r}"
    lines.append(title + (f": {sys_.description}" if sys_.description else ""))
    lines.append(f"  states       x = [{', '.join(sys_.state_names)}]")
    lines.append(f"  inputs       u = [{', '.join(sys_.input_names)}]")
    lines.append(f"  disturbances d = [{', '.join(sys_.disturbance_names) or 'none'}]")
    params = ", ".join(f"{n}={v:g}" for n, v in zip(sys_.parameter_names, sys_.p_default, strict=True))
    lines.append(f"  parameters   p = [{params}]")
    lines.append("")
    lines.append("flat output and relative degrees")
    for i, (name, r) in enumerate(zip(sys_.output_names, maps.relative_degrees, strict=True)):
        lines.append(f"  {name} = {_expr(sys_.y_expr[i])}    relative degree {r}")
    lines.append(f"  sum of relative degrees {sum(maps.relative_degrees)} == nx = {sys_.nx}")
    for out, order, names in maps.cancellations:
        lines.append(f"  {out}^({order}): the terms in {', '.join(names)} cancel algebraically (checked by value on "
                     f"the box){_held_at(maps, names)}")
    if maps.n_dbar:
        lines.append(
            f"  dbar ({maps.n_dbar_orders} derivative orders, derivative-major) = [{', '.join(maps.dbar_names)}]"
        )
    else:
        lines.append("  dbar = [] (no disturbance; n_dbar_orders = 0)")
    lines.append("")
    lines.append("flat coordinates z = to_flat(x, dbar, p)")
    width = max(len(n) for n in (*maps.z_names, *maps.v_names))
    for i, n in enumerate(maps.z_names):
        lines.append(f"  {n:<{width}} = {_expr(maps.z_expr[i])}")
    lines.append("auxiliary inputs v = flat_input(x, u, dbar, p) (v_i = y_i^(r_i))")
    for i, n in enumerate(maps.v_names):
        lines.append(f"  {n:<{width}} = {_expr(maps.v_expr[i])}")
    lines.append("")
    lines.append(f"state map x = from_flat(z, dbar, p): {maps.state_map_kind}")
    lines.append(f"  {maps.state_map_note}")
    if maps.state_map_kind == "linear":
        S, Dr = maps.state_map_matrices()
        x0 = maps.state_map_offset()
        offset = bool(np.any(x0 != 0.0))
        lines.append(f"  at the default parameters, x = S z + Dr dbar{' + x0' if offset else ''} with")
        lines.append("  S =")
        lines.append(_matrix(S, "    "))
        if offset:
            lines.append(f"  x0 = [{', '.join(f'{v:.6g}' for v in x0)}]")
        if maps.n_dbar:
            lines.append(f"  Dr (columns {', '.join(maps.dbar_names)}) =")
            lines.append(_matrix(Dr, "    "))
    elif maps.from_flat_linearization is not None:
        lin = _state_map_linearization(maps, x_op, x_op_label)
        if lin is None:
            lines.append("  linearization dx/dz: not finite at the operating point, the box centre or x = 0 (the map "
                         "is singular there)")
        else:
            x_lin, S, where = lin
            at = ", ".join(f"{n} = {v:.4g}" for n, v in zip(sys_.state_names, x_lin, strict=True))
            lines.append(f"  linearization dx/dz at {where} ({at}), dbar = 0, default parameters:")
            lines.append(_matrix(S, "    "))
            lines.extend(_conditioning_lines(maps, x_lin, S))
    lines.append(f"input map u = input_map(x, v, dbar, p): {maps.input_map_kind}")
    lines.append(f"  {maps.input_map_note}")
    if maps.decoupling is not None:
        Bd = ca.jacobian(maps.v_expr, sys_.u)
        lines.append(f"  decoupling matrix dv/du = {_expr(Bd)}")
    lines.append("")
    ver = maps.verification
    lines.append(f"verification ({ver.n_samples} Sobol samples and a local search, seed {ver.seed}, tolerance "
                 f"{ver.tolerance:g})")
    lines.append(f"  round trip state  max |from_flat(to_flat(x)) - x| / (1 + |x|)      = {ver.round_trip_state:.3e}")
    lines.append(f"  round trip input  max |flat_input(input_map(v)) - v| / (1 + |v|)   = {ver.round_trip_input:.3e}")
    worst = f"{ver.worst_error:.3e}" if math.isfinite(ver.worst_error) else "inf (an inverse has no solution there)"
    between = ver.failed_fraction == 0 and ver.worst_error >= ver.tolerance  # the local search's point
    lines.append(f"  failing samples   {100 * ver.failed_fraction:.3g} %, worst relative error found {worst}"
                 + (" at a point between the samples" if between else ""))
    if sys_.nu == 1:
        lines.append(
            f"  decoupling |dv/du| over the box: smallest {ver.decoupling_min:.4g}, largest sampled "
            f"{ver.decoupling_box_max:.4g}, ratio {ver.decoupling_ratio:.3g}"
            + ("" if ver.decoupling_varies else " (constant)")
        )
    else:
        lines.append(
            f"  decoupling matrix min rank {ver.decoupling_rank_min} (nu = {sys_.nu}), max condition number "
            f"{ver.decoupling_cond_max:.3g}, singular at {100 * ver.decoupling_singular_fraction:.0f} % of the "
            f"samples; smallest singular value {ver.decoupling_min:.4g}, "
            + (f"{ver.decoupling_ratio:.3g} of its largest sampled value {ver.decoupling_box_max:.4g}"
               if ver.decoupling_varies else "the same over the box (constant)")
        )
    if ver.decoupling_varies:
        if ver.singular_point is not None:
            pt = ", ".join(f"{k} = {v:.6g}" for k, v in ver.singular_point.items())
            lines.append(f"  SINGULAR point of the decoupling matrix inside the box (nlpsol search): {pt}")
        else:
            lines.append(f"  singular-set search (nlpsol from several starts): none within {ver.singular_tol:g} "
                         "of the box's largest value")
    if ver.message:
        lines.append(f"  {ver.message}")
    lines.append(f"  {'PASSED' if ver.passed else 'FAILED'}; derived in {maps.derivation_seconds:.3f} s")
    return "\n".join(lines)

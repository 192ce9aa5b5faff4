"""``analyze(system) -> FlatnessAnalysis``: the tests of the package run in order."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Literal

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError, UnknownOptionError
from flatmpc.flatness.analysis.box import box_ranges, half_widths, nominal
from flatmpc.flatness.analysis.candidate import analyze_candidate
from flatmpc.flatness.analysis.expressions import parse_expression
from flatmpc.flatness.analysis.fields import FieldSet, affine_form
from flatmpc.flatness.analysis.linear import NORMALIZATIONS, LinearFlatOutput, brunovsky_output
from flatmpc.flatness.analysis.linearizability import accessibility, linearizability
from flatmpc.flatness.analysis.result import FlatnessAnalysis
from flatmpc.system import FlatSystem

__all__ = ["analyze"]


def _with_output(system: FlatSystem, output: Sequence[ca.SX | str] | ca.SX | str | None) -> FlatSystem:
    if output is None:
        return system
    items: list[ca.SX | str]
    if isinstance(output, (str, ca.SX)):
        items = [output] if isinstance(output, str) else [output[i] for i in range(output.numel())]
    else:
        items = list(output)
    if len(items) != system.nu:
        raise DimensionError(
            f"analyze: output needs one expression per input ({system.nu}: {', '.join(system.input_names)}), "
            f"received {len(items)}. Give e.g. output=['ms*zs + mu*zu'] for one input."
        )
    exprs = [parse_expression(e, system) if isinstance(e, str) else e for e in items]
    return system.with_flat_output(exprs, output_names=system.output_names)


def _linearization(system: FlatSystem, ranges: Mapping[str, tuple[float, float]]) -> tuple:
    """A, B at the box's centre, whether the system is linear, and the point."""
    x, u, d = system.x, system.u, system.d
    f = ca.substitute(system.f_expr, system.p, ca.DM(system.p_default)) if system.n_p else system.f_expr
    A_e, B_e = ca.jacobian(f, x), ca.jacobian(f, u)
    exact = not ca.depends_on(ca.vertcat(ca.vec(A_e), ca.vec(B_e)), ca.vertcat(x, u))
    names = system.state_names + system.input_names + system.disturbance_names
    w0 = nominal(system, ranges, names)
    fun = ca.Function("linearization", [ca.vertcat(x, u, d)], [A_e, B_e])
    A, B = (np.asarray(m, dtype=float) for m in fun(w0))
    return A, B, exact, {n: float(v) for n, v in zip(names, w0, strict=True)}


def analyze(
    system: FlatSystem,
    *,
    output: Sequence[ca.SX | str] | ca.SX | str | None = None,
    box: Mapping[str, tuple[float, float]] | None = None,
    n_samples: int = 64,
    seed: int = 0,
    rtol: float = 1e-9,
    normalization: Literal["max", "first"] = "max",
    derive_check: bool = True,
) -> FlatnessAnalysis:
    """Is ``system`` flat, and through which output.

    Runs, on the box: the controllability (strong accessibility) rank, the static-feedback
    linearizability test (involutivity of ``G_k = span{ad_f^j g_i, j < k}``), the Brunovsky
    analysis of the system or of its linearization at the box's centre (controllability
    indices and the flat output from the inverse controllability matrix, then analysed on the
    system itself), and the candidate output's relative degrees, decoupling matrix and, when
    that is singular at every sample, its dynamic extension. Each output found is checked with
    ``derive_flatness``. Methods: :mod:`flatmpc.flatness.analysis`.

    Parameters
    ----------
    system : FlatSystem
        The system; its ``flat_output`` is the candidate unless ``output`` is given.
    output : sequence of casadi.SX or str, optional
        Another candidate, one expression per input (text in the state, disturbance and
        parameter names, e.g. ``"ms*zs + mu*zu"``).
    box : mapping of name to (low, high), optional
        Overrides ``Signal.range`` for states, inputs, disturbances and disturbance derivatives
        (``zr_d1``), in their units (per s^k for the k-th derivative).
    n_samples : int
        Sobol samples of the box (rounded up to a power of two).
    seed : int
        Seed of the Sobol scrambling.
    rtol : float
        Relative rank tolerance: singular values below ``rtol * max(shape)`` times the largest
        count as zero; input terms below ``rtol`` of their size count as cancelled.
    normalization : {"max", "first"}
        The linear flat output's rows scaled so that the largest |coefficient| is 1, or the first
        nonzero one.
    derive_check : bool
        Run ``derive_flatness`` on every output found (and on the extended system).

    Returns
    -------
    FlatnessAnalysis

    Raises
    ------
    ConfigurationError
        ``system`` is not a FlatSystem, or ``n_samples``, ``rtol`` or the box is invalid.
    UnknownOptionError
        Unknown ``normalization``, or an unknown name in ``box`` or in an output's text.
    DimensionError
        ``output`` has not one expression per input.
    """
    t0 = time.perf_counter()
    if not isinstance(system, FlatSystem):
        raise ConfigurationError(
            f"analyze: expected a flatmpc.FlatSystem, received {type(system).__name__}. Build one with "
            "FlatSystem(...) or load_model(...).system."
        )
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
        raise ConfigurationError(f"analyze: n_samples must be an integer >= 2, received {n_samples!r}.")
    if not (isinstance(rtol, (int, float)) and np.isfinite(rtol) and 0 < rtol < 1e-2):
        raise ConfigurationError(f"analyze: rtol must be a number in (0, 0.01), received {rtol!r}; e.g. 1e-9.")
    if normalization not in NORMALIZATIONS:
        raise UnknownOptionError("normalization", str(normalization), NORMALIZATIONS)
    cand_sys = _with_output(system, output)
    ranges = box_ranges(system, box)
    n_samples, seed = int(n_samples), int(seed)

    form = affine_form(system)
    fs = FieldSet(form, system, ranges, n_samples, seed, rtol)
    acc = accessibility(form, fs)
    lin_rep = linearizability(form, fs)

    A, B, exact, point = _linearization(system, ranges)
    lin: LinearFlatOutput = brunovsky_output(
        A, B, system.x, system.state_names, half_widths(system, ranges, system.state_names),
        point={} if exact else point, input_names=system.input_names, exact=exact, normalization=normalization,
        rtol=rtol,
    )
    opts = dict(n_samples=n_samples, seed=seed, rtol=rtol, derive_check=derive_check)
    lin_check = None
    if lin.flat_output is not None:
        lin_sys = system.with_flat_output([lin.flat_output[i] for i in range(system.nu)], system.output_names)
        lin_check = analyze_candidate(lin_sys, box, **opts)
    cand = analyze_candidate(cand_sys, box, **opts)
    shown = {k: ranges[k] for k in system.state_names + system.input_names + system.disturbance_names}
    return FlatnessAnalysis(
        system_name=system.name,
        state_names=system.state_names,
        input_names=system.input_names,
        disturbance_names=system.disturbance_names,
        control_affine=not form.extended,
        n_samples=fs.n_samples,
        seed=seed,
        rtol=float(rtol),
        box=shown,
        accessibility=acc,
        linearizability=lin_rep,
        linear=lin,
        linear_check=lin_check,
        candidate=cand,
        candidate_output=cand_sys.y_expr,
        seconds=time.perf_counter() - t0,
    )

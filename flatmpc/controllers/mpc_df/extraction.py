"""The one place that reads an :class:`~flatmpc.controllers.mpc_df.MPCDFController` for its C sources.

Call contract
-------------
``data = extract(controller)`` returns an :class:`ExportData`: the dimensions, the CasADi
Functions the exported C evaluates per step, the values of their constant inputs, and the
scaled box and decision scaling -- everything :mod:`flatmpc.cgen.render` writes into C (the data
contract: :mod:`flatmpc.cgen.data`). Nothing else in :mod:`flatmpc.cgen` or :mod:`flatmpc.export`
touches the controller, so a change of the controller's internals needs a change here only. It
lives with the controller (the C step of :mod:`.c_engine` and ``flatmpc export`` both call it); the
generator below it never imports a controller.

Controller attributes relied on (read only, after construction):

==========================  ==================================================================
attribute                   used as
==========================  ==================================================================
``nx, nu, Np, NU, n_dbar``  dimensions
``preview_model``           whether ``preview`` (Np, n_dbar) enters the step
``linear``                  linear state map: the fused per-step function; else the general path
``n_state_rows``,           must be 0 / False: the export solves the box QP only (rows are
``force_limits``            rejected with ConfigurationError)
``Dv, cost_scale``          decision scaling ``V = Dv Vs`` and cost scale c
``_lbs, _ubs``              the scaled box of Vs
``v_min, v_max``            unscaled bounds (the fallback clips the shifted plan to them)
``p``                       parameter values
``options``                 ``hessian_update_tol``, ``max_iter``, ``solver``
``unconstrained_path``      linear path: whether a plan inside the box skips the QP
``_step_ff``, ``_fused``    linear path: the controller's own per-step FastFunction; its
                            ``function`` is exported (split into the fast-path outputs and
                            ``u_qp``) and every input other than x, dbar, preview, v_qp is
                            constant data taken from ``_step_ff.arg``
``_lin``                    general path: ``to_flat`` and its Jacobians (x, dbar, p) -> z, Jx, Jd
``terms.Psi3, .Phi3, _Q3`` general path: prediction blocks and stage weights (Psi's block-
                            Toeplitz structure and the runs of equal Q blocks are detected)
``Rbar``                    general path: blockdiag(R)
``hess.S_H, Hs``           general path: the S the current Hessian was built at, and that Hs
``maps.input_map``          general path: u = input_map(x, v, dbar, p)
``reference``               must be None (references are not exported; the C engine's
                            runtime data admit one on a linear map: ``g0s``)
``_guard``                  InputGuard: whether a non-finite u becomes the last applied u
                            (where ``_finish_u`` runs) or 0, and whether the singular-decoupling
                            check is on (not exported: noted in ``ExportData.notes``)
==========================  ==================================================================

Also relied on: ``flatmpc.compiled.fast._dense``, the dense wrapper FastFunction builds around a
Function before compiling it, so that the exported C is the C the controller runs.

The general path mirrors ``MPCDFController._step_general`` / ``_linearize`` /
``_relinearized_terms`` in one CasADi Function (:func:`general_step_function`).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

import casadi as ca
import numpy as np

from flatmpc.cgen.data import PER_STEP_INPUTS, ExportData, StepFunction
from flatmpc.compiled.fast import _dense  # the dense wrapper FastFunction compiles (same C as the controller's)
from flatmpc.errors import ConfigurationError

__all__ = ["ExportData", "StepFunction", "extract", "general_step_function"]


def _constants(f: ca.Function, values: dict[str, np.ndarray]) -> MappingProxyType:
    out: dict[str, np.ndarray] = {}
    for i in range(f.n_in()):
        name = f.name_in(i)
        if name in PER_STEP_INPUTS:
            continue
        if name not in values:
            raise ConfigurationError(
                f"export: no value for the constant input {name!r} of {f.name()}; the extraction "
                "(flatmpc/controllers/mpc_df/extraction.py) does not know it. Update it to the controller's "
                "current per-step function."
            )
        v = np.asarray(values[name], dtype=float)
        sp = f.sparsity_in(i)
        if v.size == sp.numel() and sp.nnz() != sp.numel():
            v = np.asarray(ca.DM(ca.DM(v.reshape(sp.size(), order="F"))[sp]).nonzeros(), dtype=float)
        else:
            v = v.reshape(-1, order="F")
        if v.size != sp.nnz():
            raise ConfigurationError(
                f"export: constant input {name!r} of {f.name()} has {v.size} values, expected {sp.nnz()}."
            )
        out[name] = v.copy()
    return MappingProxyType(out)


def _select_outputs(f: ca.Function, names: list[str], new_name: str,
                    constants: dict[str, np.ndarray] | None = None) -> ca.Function:
    """``f`` restricted to some outputs (same inputs): the SX algorithm re-evaluated, so the
    generated C computes only what those outputs need, with the same operations.

    A constant input (in ``constants``, dense values) becomes a symbol with the sparsity of its
    nonzeros: the products with its exact zeros drop out (``0 * y = 0`` and ``a + 0 = a`` exactly for
    finite y), so the results are bit-for-bit those of ``f`` for finite data. An MX ``f`` (the
    controller's step function at large horizons) stays MX with dense inputs: its products with the
    constant matrices remain loops, so the C does not grow as Np^2.
    """
    if f.is_a("MXFunction"):  # loops over the constant matrices in C (size independent of Np); dense inputs
        mins = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        mres = f.call(dict(zip(f.name_in(), mins, strict=True)), True, False)  # inlined: unused nodes pruned
        return ca.Function(new_name, mins, [mres[n] for n in names], list(f.name_in()), names)
    ins = []
    for i in range(f.n_in()):
        name, shape = f.name_in(i), f.size_in(i)
        v = None if constants is None else constants.get(name)
        if v is not None and name not in PER_STEP_INPUTS and np.asarray(v).size == shape[0] * shape[1]:
            D = ca.sparsify(ca.DM(np.asarray(v, dtype=float).reshape(shape, order="F")))
            ins.append(ca.SX.sym(name, D.sparsity()))
        else:
            ins.append(ca.SX.sym(name, f.sparsity_in(i)))
    res = f.call(dict(zip(f.name_in(), [ca.densify(a) for a in ins], strict=True)))
    return ca.Function(new_name, ins, [res[n] for n in names], list(f.name_in()), names)


def _sparse_sym(name: str, value: np.ndarray) -> tuple[ca.SX, np.ndarray]:
    """An SX symbol with the sparsity of ``value``'s nonzeros, and those nonzeros (column-major)."""
    D = ca.sparsify(ca.DM(np.asarray(value, dtype=float)))
    return ca.SX.sym(name, D.sparsity()), np.asarray(D.nonzeros(), dtype=float)


def _toeplitz_blocks(Psi3: np.ndarray, nu: int) -> list[np.ndarray] | None:
    """``[a_0, ..., a_{Np-1}]`` when ``Psi_{i,j} = a_{i-j}`` (j <= i) and 0 above (exactly), else None."""
    Np = Psi3.shape[0]
    a = [Psi3[m][:, :nu] for m in range(Np)]
    for i in range(Np):
        for j in range(Np):
            blk = Psi3[i][:, j * nu : (j + 1) * nu]
            if (j <= i and not np.array_equal(blk, a[i - j])) or (j > i and np.any(blk)):
                return None
    return a


def _runs(Q3: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``(first, last)`` of stages with identical weight blocks."""
    runs = [(0, 0)]
    for i in range(1, Q3.shape[0]):
        if np.array_equal(Q3[i], Q3[runs[-1][0]]):
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    return runs


def general_step_function(controller: Any, structured: bool = True) -> StepFunction:
    """One CasADi Function for the general (nonlinear state map) step, with its constants.

    Mirrors ``_linearize`` and ``_relinearized_terms`` of the controller: ``z, Jx, Jd =
    to_flat(x, dbar)`` and its Jacobians, ``S = Jx^-1``, ``Dr = -S Jd``, per stage
    ``W_i = S Psi_i``, ``e_i = S Phi_i z + (x - S z - Dr dbar) + Dr dbar_i`` (the last term with
    the preview model; ``- Dr dbar`` is left out where x_ref holds the current dbar, ``holds_dbar`` of
    :class:`~.references.ReferenceTracker`; with a u-held prediction's drift also ``+ S (Pd [dbar; preview])_i``, Pd a
    constant input, :mod:`flatmpc.controllers.mpc_df.hold`), ``gs = Dv (sum_i W_i' Q_i e_i) / c`` and
    ``Hs = Dv (sum_i W_i' Q_i W_i + Rbar) Dv / c`` (symmetric by construction here; the scaling
    is applied as the constant multipliers Dv / c and Dv Dv' / c, equal up to rounding). The constant
    matrices are inputs with the sparsity of their nonzeros and their values are constant data.

    The sums use the structure of the condensed prediction when it is there (always, for
    :func:`~flatmpc.controllers.mpc_df_condensed.condensed_prediction`): ``Psi_{i,j} = a_{i-j}``
    with ``a_m = Ad^m Bd``, and stage weights constant over runs of stages (Q, then Q + Q_f).
    Then ``H_{jk} = sum_{i >= max(j,k)} a_{i-j}' Qt_i a_{i-k}`` with ``Qt = S' Q S`` once per run,
    from the products ``a_m' Qt a_n`` (about 2.5x fewer operations than the per-stage products;
    equal to them up to rounding). Otherwise, or with ``structured=False``, the per-stage
    formula is used.

    Returns
    -------
    StepFunction
        Inputs x, dbar, [preview], [xref (Np nx), vref (NU): with a reference, ``e_i -= x_ref_i`` and
        ``g -= Rbar v_ref``], p, A (or Psi), Phi, Q, Rbar, Dv_c = Dv / c, DvDv_c = Dv Dv' / c;
        outputs z, S, gs, Hs, chk.
    """
    c = controller
    nx, nu, nb, Np, NU = c.nx, c.nu, c.n_dbar, c.Np, c.NU
    lin = c._lin.function
    x = ca.SX.sym("x", nx)
    d = ca.SX.sym("dbar", nb)
    ins: dict[str, ca.SX] = {"x": x, "dbar": d}
    if c.preview_model and nb:
        ins["preview"] = ca.SX.sym("preview", Np * nb)
    if getattr(c, "reference", None) is not None:  # (C engine only: export rejects references)
        ins["xref"] = ca.SX.sym("xref", Np * nx)
        ins["vref"] = ca.SX.sym("vref", NU)
    p = ca.SX.sym("p", lin.size1_in(2))
    Psi3, Q3 = np.asarray(c.terms.Psi3), np.asarray(c._Q3)
    a_num = _toeplitz_blocks(Psi3, nu) if structured else None
    runs = _runs(Q3) if a_num is not None else [(i, i) for i in range(Np)]
    consts: dict[str, np.ndarray] = {"p": np.asarray(c.p, dtype=float)}
    if a_num is not None:
        A, consts["A"] = _sparse_sym("A", np.vstack(a_num))
        ins["p"], ins["A"] = p, A
    else:
        Psi, consts["Psi"] = _sparse_sym("Psi", Psi3.reshape(Np * nx, NU))
        ins["p"], ins["Psi"] = p, Psi
    Phi, consts["Phi"] = _sparse_sym("Phi", np.asarray(c.terms.Phi3).reshape(Np * nx, nx))
    Q, consts["Q"] = _sparse_sym("Q", np.hstack([Q3[r0] for r0, _ in runs]))
    Rbar, consts["Rbar"] = _sparse_sym("Rbar", c.Rbar)
    # the scaling as multipliers: gs = (Dv / c) g, Hs = (Dv Dv' / c) .* H (no divisions per step)
    dv, cost = np.asarray(c.Dv, dtype=float), float(c.cost_scale)
    Dvc, DD = ca.SX.sym("Dv_c", NU), ca.SX.sym("DvDv_c", NU, NU)
    consts["Dv_c"], consts["DvDv_c"] = dv / cost, (np.outer(dv, dv) / cost).reshape(-1, order="F")
    ins.update({"Phi": Phi, "Q": Q, "Rbar": Rbar, "Dv_c": Dvc, "DvDv_c": DD})
    zd = None
    if c.terms.Pd is not None and "preview" in ins:  # a u-held prediction's drift (mpc_df.hold)
        Pd, consts["Pd"] = _sparse_sym("Pd", np.asarray(c.terms.Pd, dtype=float))
        ins["Pd"] = Pd
        zd = ca.mtimes(Pd, ca.vertcat(d, ins["preview"]))  # z(k+1..k+Np) moved by dbar's change per sample

    z, Jx, Jd = lin(x, d, p)
    S = ca.solve(Jx, ca.SX.eye(nx))
    Dr = -ca.mtimes(S, Jd)
    # the disturbance dropped from the cost's prediction ("paper"), or held where x_ref holds it (.references)
    tr = getattr(c, "_tracker", None)
    held = tr is not None and tr.holds_dbar
    base = x - ca.mtimes(S, z) - (ca.mtimes(Dr, d) if nb and not held else 0)
    run_of = {i: r for r, (r0, r1) in enumerate(runs) for i in range(r0, r1 + 1)}
    Qr = [Q[:, r * nx : (r + 1) * nx] for r in range(len(runs))]
    # w_i = S' Q_i e_i, so that g = sum_i Psi_i' w_i
    w = []
    for i in range(Np):
        ei = ca.mtimes(S, ca.mtimes(Phi[i * nx : (i + 1) * nx, :], z)) + base
        if "preview" in ins:
            ei += ca.mtimes(Dr, ins["preview"][i * nb : (i + 1) * nb])
        if zd is not None:
            ei += ca.mtimes(S, zd[i * nx : (i + 1) * nx])
        if "xref" in ins:
            ei -= ins["xref"][i * nx : (i + 1) * nx]
        w.append(ca.mtimes(S.T, ca.mtimes(Qr[run_of[i]], ei)))
    g = ca.SX.zeros(NU)
    H = ca.SX.zeros(NU, NU)
    if a_num is not None:
        a = [A[m * nx : (m + 1) * nx, :] for m in range(Np)]
        for j in range(Np):
            gj = ca.mtimes(a[0].T, w[j])
            for i in range(j + 1, Np):
                gj += ca.mtimes(a[i - j].T, w[i])
            g[j * nu : (j + 1) * nu] = gj
        Qt = [ca.mtimes(S.T, ca.mtimes(Qr[r], S)) for r in range(len(runs))]
        b = [[ca.mtimes(Qt[r], a[n]) for n in range(Np)] for r in range(len(runs))]
        h: dict[tuple[int, int, int], ca.SX] = {}

        def hh(r: int, m: int, n: int) -> ca.SX:
            if (r, m, n) not in h:
                h[r, m, n] = ca.mtimes(a[m].T, b[r][n])
            return h[r, m, n]

        for j in range(Np):
            for k in range(j, Np):
                blk = ca.SX.zeros(nu, nu)
                for i in range(k, Np):
                    blk += hh(run_of[i], i - j, i - k)
                H[j * nu : (j + 1) * nu, k * nu : (k + 1) * nu] = blk
                if k > j:
                    H[k * nu : (k + 1) * nu, j * nu : (j + 1) * nu] = blk.T
    else:
        for i in range(Np):
            Wi = ca.mtimes(S, Psi[i * nx : (i + 1) * nx, :])
            g += ca.mtimes(Psi[i * nx : (i + 1) * nx, :].T, w[i])
            H += ca.mtimes(Wi.T, ca.mtimes(Qr[run_of[i]], Wi))
        H = 0.5 * (H + H.T)
    H = H + Rbar
    if "vref" in ins:
        g -= ca.mtimes(Rbar, ins["vref"])
    gs = Dvc * g
    outs = {
        "z": ca.densify(z),
        "S": ca.densify(S),
        "gs": ca.densify(gs),
        "Hs": ca.densify(DD * H),
        "chk": ca.densify(ca.sum1(gs) + ca.sum1(z)),
    }
    f = ca.Function("flatmpc_general_step", list(ins.values()), list(outs.values()), list(ins), list(outs))
    return StepFunction(f, MappingProxyType(consts))


def extract(controller: Any, *, sparse_constants: bool = True) -> ExportData:
    """The export data of an MPC-DF controller (module docstring lists the attributes read).

    ``sparse_constants=False`` keeps the linear step function's constant inputs dense, so that the
    generated C does not depend on where their values are zero (the C engine's runtime data). It
    also admits a reference: on a linear state map its terms are the step function's ``g0s``
    input, which the C engine rewrites at run time as the reference moves; on a nonlinear one the
    general step function takes x_ref and v_ref over the horizon as per-step inputs (the exported
    C, whose data are static, would track only the value at construction, so export rejects it).

    Raises
    ------
    ConfigurationError
        Not an MPC-DF controller, or a configuration the export does not support (state
        constraints or actuator limits, i.e. QP rows; an input map CasADi cannot generate).
    """
    from flatmpc.controllers.mpc_df import MPCDFController

    if not isinstance(controller, MPCDFController):
        raise ConfigurationError(
            f"flatmpc export: expected an MPC-DF controller (MPCDFController), received "
            f"{type(controller).__name__}. Build it with make_mpc_df / make_mpc_df_preview."
        )
    c = controller
    if c.n_state_rows or c.force_limits:
        what = " and ".join([*([f"{c.n_state_rows} state-constraint rows"] if c.n_state_rows else []),
                             *(["actuator limits"] if c.force_limits else [])])
        raise ConfigurationError(
            f"flatmpc export: {c.name} has {what}; the exported C solves the box-constrained QP only. "
            "Drop state_constraints, soft_constraints and u_min/u_max for the export (flatmpc export --set "
            "u_min=None --set u_max=None --set soft_constraints=() --set state_constraints=(); v bounds are "
            "supported; the per-step re-discretization that limits bring goes with them)."
        )
    if c.options.hold_update_tol is not None:
        raise ConfigurationError(
            f"flatmpc export: {c.name} re-discretizes its u-held prediction per step (hold_update_tol="
            f"{c.options.hold_update_tol:g}), which the exported C does not: its data are the constructed "
            "prediction's. Export with --set hold_update_tol=None (K at the operating point)."
        )
    if getattr(c, "reference", None) is not None and sparse_constants:
        raise ConfigurationError(
            f"flatmpc export: {c.name} tracks a setpoint or trajectory, and without QP rows (no input or state "
            "limits) the exported C is the box-QP step, which regulates to the flat origin only; the export with "
            "QP rows takes references (as data, or at run time through <tag>_set_reference). Keep the model's "
            "input limits (no --set u_min=None / u_max=None), or export a scenario without a setpoint."
        )
    guard = getattr(c, "_guard", None)
    singular_guard = guard is not None and getattr(guard, "_check", None) is not None
    # Which replacement of a non-finite u the controller applies: the last applied u where it
    # runs _finish_u (general path, limits, a varying decoupling matrix), else 0.
    hold_last_u = guard is not None and (not c.linear or c.force_limits or singular_guard)
    notes = ()
    if singular_guard:
        notes = ("the Python controller replaces u by the last applied one when the decoupling matrix is "
                 "near singular; the C applies the input map's u (only a non-finite u is replaced)",)
    funcs: dict[str, StepFunction] = {}
    if c.linear:
        ff = c._step_ff
        if ff is None or not c._fused:
            raise ConfigurationError(
                f"flatmpc export: the input map of {c.system.name!r} ({c.maps.input_map_kind}) cannot take CasADi "
                "symbols, so it cannot be generated to C. Give the model an explicit input map."
            )
        f = _dense(ff.function)  # what FastFunction evaluates
        values = {k: np.asarray(v) for k, v in ff.arg.items()}
        # the decoupling screens (InputGuard.screen_expression) serve the Python guard, which the exported C
        # does not reproduce (notes above): only flatmpc's own C step (sparse_constants=False) computes them
        screens = [n for n in ("screen", "screen_qp") if n in f.name_out() and not sparse_constants]
        py_only = ("u_qp", "screen", "screen_qp")
        step_outs = [n for n in f.name_out() if n not in py_only] + [n for n in screens if n == "screen"]
        for role, keep in (("step", step_outs), ("u_qp", ["u_qp"] + [n for n in screens if n == "screen_qp"])):
            g = _select_outputs(f, keep, f"{f.name()}_{role}", values if sparse_constants else None)
            funcs[role] = StepFunction(g, _constants(g, values))
    else:
        funcs["lin"] = general_step_function(c)
        im = _dense(c.maps.input_map)  # as the controller's FastFunction _alpha_u evaluates it
        funcs["input_map"] = StepFunction(im, _constants(im, {"p": np.asarray(c.p, dtype=float)}))
    NU = c.NU
    return ExportData(
        name=c.name,
        system_name=c.system.name,
        nx=c.nx,
        nu=c.nu,
        n_dbar=c.n_dbar,
        Np=c.Np,
        NU=NU,
        preview=bool(c.preview_model and c.n_dbar),
        linear=bool(c.linear),
        functions=MappingProxyType(funcs),
        lbs=np.asarray(c._lbs, dtype=float).copy(),
        ubs=np.asarray(c._ubs, dtype=float).copy(),
        Dv=np.asarray(c.Dv, dtype=float).copy(),
        v_lo=np.tile(np.asarray(c.v_min, dtype=float), c.Np),
        v_hi=np.tile(np.asarray(c.v_max, dtype=float), c.Np),
        Hs=np.asarray(c.Hs, dtype=float).copy(),
        S_H=np.asarray(c.hess.S_H, dtype=float).copy(),
        hessian_update_tol=float(c.options.hessian_update_tol),
        fast_path=bool(c.unconstrained_path),
        max_iter=int(c.options.max_iter),
        reference_solver=str(getattr(c, "solver_name", c.options.solver)),
        hold_last_u=bool(hold_last_u),
        notes=notes,
    )

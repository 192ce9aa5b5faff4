"""C sources of MPC-DF's step with QP rows as a standalone library, from :class:`~flatmpc.cgen.data.RowsExportData`.

Call contract
-------------
``paths = write_rows_sources(data, out_dir)`` writes into ``out_dir`` (created if missing)::

    <tag>.h              the API: <tag>_init / _step / _reset / _free, the dimensions, the status codes
    <tag>.c              the controller's data as C constants (every constructor argument and every
                         field of the kernel's state) and the API over the kernel
    <tag>_kernel.c       the kernel as one translation unit (#includes, in the order flatmpc's own C
                         step compiles them): <tag>_casadi.c, flatmpc_softqp.c, flatmpc_force_qp.c,
                         flatmpc_residual.c, flatmpc_condense.c (its sizes compiled in), flatmpc_rows_step.c;
                         for a constant within-sample feedback (``sizes["fixed_hold"]``) or one at the
                         measured state (``sizes["state_hold"]``) without the residual, with
                         FLATMPC_RS_FIXED_HOLD or FLATMPC_RS_STATE_HOLD defined (flatmpc.cgen.rows_step)
    <tag>_names.h        every external C name of the kernel defined to <tag>_<name> (exports of different
                         controllers link into one program), included by <tag>.c and <tag>_kernel.c
    <tag>_casadi.c       the kernel's CasADi Functions (CasADi's CodeGenerator)
    flatmpc_{softqp,force_qp,residual,rows_step}.c/.h   the kernel's sources (flatmpc, MIT)
    daqp/                the vendored DAQP C sources with their LICENSE (MIT) and README.md, each its own
                         translation unit (as flatmpc's own C step links them: separate objects)
    test_<tag>.c         C replay harness: step over replay.bin, compare u and the plan
    bench_<tag>.c        C benchmark: time step over replay.bin (median, p99, max)
    flatmpc_replay.h, Makefile, CMakeLists.txt, LICENSE

and returns the written paths by role (``daqp/<file>`` roles for the vendored files). Double
precision only (the kernel is written in double). ``init`` allocates the kernel's buffers (the
kernel's constructors, :mod:`flatmpc.cgen.rows_step`); ``step`` allocates nothing. The size cap of
one C source (``$FLATMPC_MAX_C_MB``) applies to every rendered text.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.cgen import rows_step
from flatmpc.cgen.condense import condense_defines
from flatmpc.cgen.daqp_c import _HEADERS, _SOURCES, DAQP_DIR
from flatmpc.cgen.data import RowsExportData
from flatmpc.cgen.force_qp import casadi_source
from flatmpc.cgen.render import TEMPLATES, _c_number
from flatmpc.cgen.rows_step import FIELDS
from flatmpc.errors import ConfigurationError

__all__ = ["DAQP_UNITS", "FALLBACK_DEC", "FALLBACK_REACH", "KERNEL_TEMPLATES", "ROWS_C_SOURCES", "STEP_CALL",
           "controller_placeholders", "data_declarations", "dimension_defines", "fallback_functions",
           "fallback_source", "force_qp_new_call", "is_fixed_hold", "is_state_hold", "kernel_and_build_texts",
           "kernel_names_header", "kernel_templates",
           "plan_tolerance", "render_rows_sources", "rows_tolerance", "soft_hessian", "write_rows_sources",
           "write_texts"]

DAQP_GLUE = "flatmpc_daqp.c"
"""flatmpc's glue over DAQP (in ``vendor/daqp/``): compiled in the kernel's unit, after DAQP's ``utils.h``
(it calls ``daqp_update_ldp``, which that header declares)."""
DAQP_UNITS = tuple(f"daqp/{n}" for n in _SOURCES if n != DAQP_GLUE)
"""DAQP's own sources, each a translation unit (they compile in parallel; eq_elim.c alone takes ~3 s at -O2)."""
ROWS_C_SOURCES = ("{tag}.c", "{tag}_kernel.c", *DAQP_UNITS)
"""The library's translation units (the build compiles exactly these, with ``-Idaqp``)."""
KERNEL_TEMPLATES = ("flatmpc_softqp.h", "flatmpc_softqp.c", "flatmpc_force_qp.h", "flatmpc_force_qp.c",
                    "flatmpc_residual.h", "flatmpc_residual.c", "flatmpc_condense.h", "flatmpc_condense.c",
                    *rows_step.STEP_TEXTS)
"""The kernel's flatmpc sources, copied verbatim (the order of the kernel's translation unit)."""
CASADI_NAMES = {"holdjac": "flatmpc_step_holdjac", "umap": "flatmpc_step_umap", "alpha": "flatmpc_rows_alpha",
                "sample": "flatmpc_res_sample"}
"""The C names the kernel calls its generated Functions by (:class:`~flatmpc.cgen.rows_step.CompiledRowsStep`)."""

STEP_CALL = """  c->qp_flag = flatmpc_rows_step_step(c->k);
  solves = (int)c->info[0];
  accepted = c->info[2] != 0.0;"""
"""The kernel's call of one step (``accepted``: re-condensed, ``solves``: the QP solves; the step's locals)."""
CONDENSE_ARGS = ("A", "B", "d", "Ts", "S", "Dr", "Q3", "R", "Cz", "Cv", "Cd", "q0", "Wq", "W1", "W2", "Dv",
                 "cost_scale", "a", "rs", "xc")
"""``flatmpc_condense_new``'s arguments after the sizes (flatmpc_condense.h), in order."""


def _array(name: str, values: np.ndarray, ctype: str = "double") -> str:
    vals = np.asarray(values, dtype=float).reshape(-1)
    if vals.size == 0:
        return f"static const {ctype} {name}[1] = {{0}};"
    fmt = (lambda v: str(int(v))) if ctype == "int" else _c_number
    body = ",\n  ".join(", ".join(fmt(v) for v in vals[i : i + 4]) for i in range(0, vals.size, 4))
    return f"static const {ctype} {name}[{vals.size}] = {{\n  {body}\n}};"


def _constructed_hessian(data: RowsExportData) -> np.ndarray:
    """The QP's scaled Hessian at construction (the ``Hs`` field, or the QP constructor's ``H``), (NU, NU)."""
    H = data.fields["Hs"] if "Hs" in data.fields else data.arrays["H"]
    return np.asarray(H, dtype=float).reshape(data.NU, data.NU)


def soft_hessian(data: RowsExportData) -> np.ndarray:
    """The Hessian of the QP the kernel solves with its soft rows' slacks active, (NU, NU) (scaled units).

    A soft row ``l_i - s_i <= A_i x <= u_i + s_i`` with the penalty ``q_i s_i + h_i s_i^2 / 2`` adds
    ``h_i A_i' A_i`` to the Hessian over x wherever its slack is active (the slack eliminated: ``s_i =
    A_i x - u_i``); the constructed ``Hs`` plus every soft row's term is the QP at its worst-conditioned
    working set of soft rows (hard rows only restrict x, which does not raise the reduced Hessian's
    condition number).
    """
    nv = data.NU
    H = _constructed_hessian(data)
    soft = np.asarray(data.arrays["soft"], dtype=float).astype(int)
    if not soft.size:
        return H
    A = np.asarray(data.arrays["A"], dtype=float).reshape(-1, nv)[soft]
    h = np.asarray(data.arrays["h"], dtype=float).reshape(-1)
    return H + A.T @ (h[:, None] * A)


def rows_tolerance(data: RowsExportData) -> tuple[str, str]:
    """The replay tolerance of ``make test`` and where it comes from.

    ``max(1e-9, NU eps max(cond(Hs), cond(Hsoft)), 2 spread_u)`` with ``Hs`` the QP's constructed Hessian and
    ``Hsoft`` the same with its soft rows' L2 penalty (:func:`soft_hessian`): a backward-stable factorization of
    an NU-variable system (DAQP's LDL') determines its solution to about ``NU eps cond`` relative, and the QP
    solved is between the two (no soft row beyond its limit: Hs; all of them: Hsoft); below that two correct
    solves (C and Python, with sums in other orders) may differ. ``spread_u`` (``data.reals``, measured at
    export: :func:`flatmpc.export.replay.self_spread`) is how far the Python step moves from its own recording
    when its measured states are perturbed by 1e-15: where the closed loop's QPs amplify rounding over many
    steps (a plant in kelvin re-discretized along the plan), the C step moves as far. Returns the tolerance as
    C text and the reason.
    """
    nv = data.NU
    cond_h = float(np.linalg.cond(_constructed_hessian(data)))
    cond_s = float(np.linalg.cond(soft_hessian(data)))
    cond = max(cond_h, cond_s)
    tol = max(1e-9, nv * np.finfo(float).eps * cond) if math.isfinite(cond) else 1e-9
    which = "cond(Hsoft)" if cond_s >= cond_h else "cond(Hs)"
    why = (f"max(1e-9, NU eps max(cond(Hs), cond(Hsoft))), NU = {nv}, {which} the larger: cond(Hs) = {cond_h:.3g}, "
           f"cond(Hsoft) = {cond_s:.3g} (the QP's Hessian without and with its soft rows' L2 penalty)")
    spread = float((getattr(data, "reals", None) or {}).get("spread_u", 0.0))
    if 2.0 * spread > tol:
        tol = 2.0 * spread
        why = (f"twice the Python step's own spread {spread:.3g}: perturbed by 1e-15 in its measured states it "
               f"moves u that far from its recording (above the QP's conditioning: {why})")
    return f"{tol:.2g}", why


def plan_tolerance(data: RowsExportData) -> tuple[str, str]:
    """The replay tolerance of ``make test`` on the plan, and where it comes from: :func:`rows_tolerance`, or for a
    nonlinear state map (the iterations along the plan) the larger of it and their stopping tolerance
    ``linearization_tol``.

    The iterations stop at the first iterate that moves the plan by less than ``linearization_tol`` (relative to
    its scale): a plan is a point within that tolerance of the iterations' fixed point, and two correct steps
    whose sums differ by rounding (C and Python) can end at iterates that differ by up to it, where every
    iterate's QP amplifies the rounding by its conditioning. The input, the plan's first move through the input
    map, keeps :func:`rows_tolerance`. Returns the tolerance as C text and the reason.
    """
    tol, why = rows_tolerance(data)
    spread = float((getattr(data, "reals", None) or {}).get("spread_plan", 0.0))
    if 2.0 * spread > float(tol):
        tol, why = f"{2.0 * spread:.2g}", (f"twice the Python step's own spread {spread:.3g} on the plan (perturbed by "
                                           "1e-15 in its measured states)")
    lin_tol = (getattr(data, "reals", None) or {}).get("lin_tol")
    if lin_tol is None or not float(lin_tol) > float(tol):
        return tol, why
    why = (f"the iterations' stopping tolerance linearization_tol = {float(lin_tol):g} (the C and the Python plan are "
           "both within it of the same fixed point)")
    return f"{float(lin_tol):.2g}", why


def _template(name: str, data: RowsExportData) -> str:
    text = (TEMPLATES / name).read_text()
    tag = data.tag
    tol, why = rows_tolerance(data) if "@TOL_" in text else ("", "")
    tol_plan, why_plan = plan_tolerance(data) if "@TOL_PLAN" in text else ("", "")
    return (text.replace("@tag@", tag).replace("@TAG@", tag.upper()).replace("@system@", data.system_name)
            .replace("@TOL_DOUBLE@", tol).replace("@TOL_WHY@", why).replace("@TOL_PLAN@", tol_plan)
            .replace("@TOL_PLAN_WHY@", why_plan).replace("@DAQP_UNITS@", " ".join(DAQP_UNITS)))


def kernel_templates(data: RowsExportData) -> tuple[str, ...]:
    """The kernel's flatmpc sources of ``data``: :data:`KERNEL_TEMPLATES`, without the residual's C for a constant
    within-sample feedback (``sizes["fixed_hold"]``) or one feedback at the measured state
    (``sizes["state_hold"]``): the kernel then neither calls nor ships it."""
    if not (is_fixed_hold(data) or is_state_hold(data)):
        return KERNEL_TEMPLATES
    return tuple(n for n in KERNEL_TEMPLATES if n != "flatmpc_residual.c")


def is_fixed_hold(data: Any) -> bool:
    """Whether ``data`` is the step of a constant within-sample feedback (:mod:`flatmpc.cgen.rows_step`)."""
    return bool(int(data.sizes.get("fixed_hold", 0)))


def is_state_hold(data: Any) -> bool:
    """Whether ``data`` is the step of one feedback at the measured state (:mod:`flatmpc.cgen.rows_step`)."""
    return bool(int(data.sizes.get("state_hold", 0)))


def _kernel_unit(tag: str, nx: int, nu: int, nb: int, templates: tuple[str, ...], define: str | None) -> str:
    ours = list(condense_defines(nx, nu, nb))  # the sizes compiled in, before the residual's and condensing's sources
    for n in templates:
        if n == "flatmpc_rows_step.h" and define:
            ours.append(define)  # the fixed or the state hold, no residual (before the step's source)
        if n.endswith(".c"):
            ours.append(f'#include "{n}"')
    return "\n".join([
        f"/* {tag}_kernel.c: MPC-DF's step with QP rows as one translation unit, the sources in the order",
        " * flatmpc's own C step compiles them: the generated Functions, the soft-row QP, the actuator rows,",
        " * the residual, the re-condensing and the step (flatmpc, MIT), and flatmpc's glue over DAQP; DAQP's",
        " * own sources (daqp/, MIT, daqp/LICENSE) are translation units of their own.",
        " * Build with -Idaqp. The kernel's per-phase profile reads clock_gettime (POSIX); -DFLATMPC_NO_PROFILE",
        " * for a target without it (the profile then stays 0). */",
        "#define _POSIX_C_SOURCE 199309L",
        f'#include "{tag}_names.h"', f'#include "{tag}_casadi.c"', '#include "utils.h"',
        f'#include "daqp/{DAQP_GLUE}"', *ours, ""])


def _field_ids() -> str:
    return "\n".join(f"#define F_{n} {i}" for i, n in enumerate(FIELDS))


def _check_fields(data: RowsExportData) -> None:
    unknown = sorted(set(data.fields) - set(FIELDS))
    if unknown:
        raise ConfigurationError(f"export: fields {unknown} are not fields of the C step with rows "
                                 f"(flatmpc.cgen.rows_step.FIELDS); re-run the extraction of this flatmpc version.")


RESIDUAL_ARRAYS = ("M", "N", "z0", "W1", "W2")
"""The actuator arrays only the residual reads (a step without one, the fixed or the state hold, does not declare
them)."""


def data_declarations(data: Any, skip: tuple[str, ...] = ()) -> list[str]:
    """The C constants every exported step with rows declares from its data: the actuator QP's arrays
    (``<tag>_a_*``, the soft rows' indices as int; not those in ``skip``), the C state's fields
    (``<tag>_f_*``), the plan's bounds and the recovery's data (``<tag>_rec_*``)."""
    tag, a = data.tag, data.arrays
    decls = [_array(f"{tag}_a_soft", a["soft"], "int")]
    decls += [_array(f"{tag}_a_{k}", v) for k, v in a.items()
              if k != "soft" and k not in skip and (k != "fscale" or np.size(v))]
    decls += [_array(f"{tag}_f_{k}", v) for k, v in data.fields.items()]
    decls += [_array(f"{tag}_v_lo", data.v_lo), _array(f"{tag}_v_hi", data.v_hi)]
    decls += [_array(f"{tag}_rec_{k}", v) for k, v in data.recovery.items()]
    return decls


def force_qp_new_call(data: Any) -> str:
    """The controller's C call that builds the actuator QP (``fq = flatmpc_force_qp_new(...)``), the same in
    every export with rows (linear and nonlinear state map)."""
    tag, z, r, a = data.tag, data.sizes, data.reals, data.arrays
    nr = int(z["m"]) - int(z["n_stages"]) * int(z["nu"])
    fs = f"{tag}_a_fscale" if np.asarray(a["fscale"]).size else "NULL"
    return (f"  fq = flatmpc_force_qp_new({z['nx']}, {z['nu']}, {z['n_dbar']}, {z['n_p']}, {z['Np']}, "
            f"{z['n_stages']}, {nr}, {z['n_soft']},\n      {tag}_a_soft, {tag}_a_q, {tag}_a_h, {tag}_a_H, {tag}_a_g, "
            f"{tag}_a_lb, {tag}_a_ub, {tag}_a_A, {tag}_a_l,\n      {tag}_a_u, {tag}_a_u_min, {tag}_a_u_max, "
            f"{tag}_a_Dv, {fs}, {(z['n_p'] and f'{tag}_a_p') or 'NULL'}, {_c_number(r['relin_tol'])}, "
            f"{_c_number(r['primal_tol'])}, {z['iter_limit']});")


def controller_placeholders(text: str, data: Any) -> str:
    """``text`` with the placeholders both exported controllers with rows share filled: the fallback
    (:func:`fallback_source`), the QP's and the recovery's iteration caps, the actuator rows' count, the
    recovery's penalty, the primal tolerance."""
    z, r = data.sizes, data.reals
    return (text.replace("@FALLBACK@", fallback_source(data)).replace("@ITER_LIMIT@", str(int(z["iter_limit"])))
            .replace("@REC_ITER_LIMIT@", str(int(z["rec_iter_limit"])))
            .replace("@NFORCE@", str(int(z["n_stages"]) * data.nu))
            .replace("@REC_LIN@", _c_number(r["rec_lin"])).replace("@REC_QUAD@", _c_number(r["rec_quad"]))
            .replace("@PRIMAL_TOL@", _c_number(r["primal_tol"])))


FALLBACK_DEC = "flatmpc_fb_dec"
"""The C name of the generated decoupling matrix the fallback's singular-value check calls (``check`` 2) and its
rounding test (``round``)."""
FALLBACK_REACH = "flatmpc_fb_reach"
"""The C name of the generated flat input at the input limits (``reach``: InputReach's decision)."""


def fallback_source(data: Any) -> str:
    """The controller's fallback and input safety (``templates/fallback.c.in``) filled from ``data.fallback``
    (:func:`flatmpc.export.fallback.fallback_data`): its constants and the laws' arrays as C.

    Raises
    ------
    ConfigurationError
        ``data`` carries no fallback data (it was not built by :func:`flatmpc.export.export_mpc_df`).
    """
    fb = data.fallback
    if not fb:
        raise ConfigurationError(
            f"export: the data of {data.tag} carry no fallback data; build them with flatmpc.export.export_mpc_df "
            "(which reads the controller's fallback laws, flatmpc.export.fallback.fallback_data).")
    tag = data.tag
    flat, plant = np.size(fb["K_z"]) > 0, np.size(fb["K_x"]) > 0
    used = ("z_eq", "z_t0", "v_t0", *(("x_lo", "x_hi") if fb["box"] else ()), *(("K_z",) if flat else ()),
            *(("K_x", "x_eq", "u_eq") if plant else ()))  # the arrays the C reads (no unused constant)
    arrays = {k: fb[k] for k in used}
    rounding, reach = bool(fb.get("round")), fb.get("reach")
    if rounding:
        arrays.update({k: fb[k] for k in ("u_lo", "u_hi", "tol_lo", "tol_hi")})
    if reach is not None:
        arrays.update({"r_lo": reach["u_lo"], "r_hi": reach["u_hi"], "r_rest": reach["u_rest"],
                       "r_tol": reach["span_tol"]})
    decls = "\n".join(_array(f"{tag}_fb_{k}", v) for k, v in arrays.items())
    text = (TEMPLATES / "fallback.c.in").read_text()
    return (text.replace("@FB_DATA@", decls).replace("@FB_RUN_MAX@", str(int(fb["run_max"])))
            .replace("@FB_BOX@", str(int(bool(fb["box"])))).replace("@FB_FLAT@", str(int(flat)))
            .replace("@FB_PLANT@", str(int(plant))).replace("@FB_CHECK@", str(int(fb["check"])))
            .replace("@FB_ROUND@", str(int(rounding))).replace("@FB_DEC@", str(int(fb.get("decoupling") is not None)))
            .replace("@FB_REACH@", str(int(reach is not None)))
            .replace("@FB_TOL@", _c_number(float(fb["tol"]))).replace("@tag@", tag).replace("@TAG@", tag.upper()))


def fallback_functions(data: Any) -> dict[str, Any]:
    """The generated Functions the fallback calls, by C name (the decoupling matrix for ``check`` 2 and the
    rounding test, the flat input at the input limits for the reach)."""
    dec, reach = data.fallback.get("decoupling"), data.fallback.get("reach")
    out = {} if dec is None else {FALLBACK_DEC: dec}
    if reach is not None:
        out[FALLBACK_REACH] = reach["function"]
    return out


def dimension_defines(data: Any, linear: bool) -> str:
    """The header's ``#define <TAG>_NX ...`` block of an export with rows (``<TAG>_LINEAR``: the state map's kind)."""
    TAG, z = data.tag.upper(), data.sizes
    return "\n".join(f"#define {TAG}_{k} {v}" for k, v in (
        ("NX", data.nx), ("NU", data.nu), ("NDBAR", data.n_dbar), ("NP", data.Np), ("NV", data.NU),
        ("NPREVIEW", data.Np if data.preview else 0), ("NC", z["nc"]), ("NROWS", z["m"]), ("LINEAR", int(linear))))


def render_rows_sources(data: RowsExportData) -> dict[str, str]:
    """The library's texts by role (module docstring); the vendored DAQP files are not among them."""
    _check_fields(data)
    tag, z, r = data.tag, data.sizes, data.reals
    define = (rows_step.FIXED_HOLD if is_fixed_hold(data) else rows_step.STATE_HOLD if is_state_hold(data)
              else None)
    no_residual = define is not None
    decls = data_declarations(data, RESIDUAL_ARRAYS if no_residual else ())
    cd = data.condense
    cargs = []
    for k in CONDENSE_ARGS:
        if np.ndim(cd[k]):
            decls.append(_array(f"{tag}_c_{k}", cd[k]))
            cargs.append(f"{tag}_c_{k}")
        else:
            cargs.append(_c_number(float(cd[k])))
    rs_new = ("  rs = NULL; /* a constant feedback, or one at the measured state: no residual */\n" if no_residual else
              f"  rs = flatmpc_residual_new({z['nx']}, {z['nu']}, {z['n_dbar']}, {z['nd']}, {z['n_p']}, {z['Np']}, "
              f"{z['hermite_orders']}, {_c_number(r['Ts'])},\n      {tag}_a_M, {tag}_a_N, {tag}_a_z0, {tag}_a_W1, "
              f"{tag}_a_W2, {tag}_a_p);\n")
    box = (f"  if (fq && !flatmpc_force_qp_box(fq, {tag}_a_box_lo, {tag}_a_box_hi)) {{ /* the maps' box */\n"
           "    flatmpc_force_qp_free(fq);\n    fq = NULL;\n  }\n")
    new = (force_qp_new_call(data) + "\n" + box + rs_new +
           f"  cd = flatmpc_condense_new({z['nx']}, {z['nu']}, {z['n_dbar']}, {z['Np']}, {z['nq']}, {z['nc']}, "
           f"{int(bool(cd['preview']))},\n      " + ", ".join(cargs) + ");")
    rows_args = (f"{z['nx']}, {z['nu']}, {z['n_dbar']}, {z['n_p']}, {z['Np']}, {z['nc']}, {z['n_stages']}, "
                 f"{z['n_more']}, {_c_number(r['tol'])}")
    sizes = {k: np.asarray(v).size for k, v in data.fields.items()}
    puts = {k: f"  ok &= put(c->k, F_{k}, {tag}_f_{k}, {sizes[k]});" for k in data.fields}
    load = "\n".join(puts[k] for k in data.reset_fields)
    init = "\n".join(puts[k] for k in data.fields if k not in data.reset_fields)
    dims = dimension_defines(data, linear=True)
    body = (controller_placeholders(_template("rows_controller.c.in", data), data).replace("@FIELD_IDS@", _field_ids())
            .replace("@DATA@", "\n\n".join(decls)).replace("@LOAD@", load).replace("@NEW@", new)
            .replace("@ROWS_NEW_ARGS@", rows_args).replace("@FIELDS_INIT@", init)
            .replace("@STEP_CALL@", STEP_CALL).replace("@HAS_DRIFT@", str(int(z["has_drift"])))
            .replace("@HAS_RESIDUAL@", str(int(not no_residual))))
    n_ref = str(int(z.get("n_ref", 0)))
    texts = {"header": _template("rows_controller.h.in", data).replace("@DIMS@", dims).replace("@NREF@", n_ref),
             "controller": body,
             "kernel": _kernel_unit(tag, data.nx, data.nu, data.n_dbar, kernel_templates(data), define),
             "casadi": ("/* Generated by flatmpc export with casadi.CodeGenerator; do not edit. */\n"
                        + casadi_source({**{CASADI_NAMES[k]: f for k, f in data.functions.items()},
                                         **fallback_functions(data)}))}
    texts.update(kernel_and_build_texts(data, kernel_templates(data)))
    return texts


def kernel_and_build_texts(data: Any, kernel_templates: tuple[str, ...]) -> dict[str, str]:
    """The texts every exported step with rows ships besides its controller: the kernel's templates (by file
    name), the replay reader, the licence, the C test, the bench, the Makefile and the CMakeLists (by role)."""
    texts = {name: (TEMPLATES / name).read_text() for name in kernel_templates}
    for role, name in (("replay_io", "flatmpc_replay.h"), ("license", "LICENSE")):
        texts[role] = (TEMPLATES / name).read_text()
    for role, name in (("test", "test_rows.c.in"), ("bench", "bench_rows.c.in"), ("makefile", "Makefile_rows.in"),
                       ("cmake", "CMakeLists_rows.txt.in")):
        texts[role] = _template(name, data)
    return texts


_EXTERNAL = re.compile(r"^(?!static\b|typedef\b|extern\b|return\b)(?:CASADI_SYMBOL_EXPORT\s+)?[A-Za-z_][\w \t*]*?"
                       r"[\s*]([A-Za-z_]\w*)\s*\(", re.M)
"""A function declared or defined at file scope with external linkage (a line that starts with its type)."""
_MACRO = re.compile(r"^\s*#\s*define\s+(\w+)", re.M)


def kernel_names_header(tag: str, texts: list[str]) -> str:
    """``<tag>_names.h``: every external C name of the kernel's translation unit (``texts``: its generated
    Functions, flatmpc's kernel sources and headers, the DAQP glue) defined to ``<tag>_<name>``.

    Each export's kernel has its sizes compiled in: without the prefix, two exported controllers linked into
    one program would share one definition of each kernel function (a static archive gives the first one,
    shared libraries interpose), and one of them would run the other's sizes. DAQP's own objects are the
    same code in every export and keep their names."""
    macros = {m.group(1) for text in texts for m in _MACRO.finditer(text)}  # CasADi's own prefixed helpers
    names = sorted({m.group(1) for text in texts for m in _EXTERNAL.finditer(text)} - macros)
    guard = f"{tag.upper()}_NAMES_H"
    return "\n".join([f"/* {tag}_names.h: the kernel's external C names prefixed with the tag, so that exports of",
                      " * different controllers link into one program. Generated by flatmpc export. */",
                      f"#ifndef {guard}", f"#define {guard}",
                      "/* CasADi's helpers (casadi_sq, casadi_fmax, ...) through its CASADI_PREFIX */",
                      "#define CASADI_CODEGEN_PREFIX", f"#define CODEGEN_PREFIX {tag}_cg_",
                      *(f"#define {n} {tag}_{n}" for n in names), "#endif", ""])


def write_rows_sources(data: RowsExportData, out_dir: str | Path) -> dict[str, Path]:
    """Write the C library of ``data`` into ``out_dir`` (module docstring); returns paths by role."""
    texts = render_rows_sources(data)
    return write_texts(data, texts, kernel_templates(data), out_dir)


def write_texts(data: Any, texts: dict[str, str], kernel_templates: tuple[str, ...],
                out_dir: str | Path) -> dict[str, Path]:
    """Write a rendered rows export (``texts`` by role, the kernel's files ``kernel_templates`` among them) and
    the vendored DAQP into ``out_dir``, after checking every text against the size cap; paths by role."""
    from flatmpc.compiled.size_cap import max_c_bytes

    kernel = [texts["casadi"], *(texts[n] for n in kernel_templates), (DAQP_DIR / DAQP_GLUE).read_text()]
    texts = {**texts, "names": kernel_names_header(data.tag, kernel)}
    cap = max_c_bytes()
    for role, text in texts.items():
        size = len(text.encode())
        if size > cap:
            raise ConfigurationError(
                f"export: the {role} source of {data.tag} (Np = {data.Np}) is {size / 1e6:.3g} MB, over the size cap "
                f"of {cap / 1e6:g} MB of one C source (it grows with Np); nothing was written. Export a shorter "
                "horizon (--set Np=...), or set FLATMPC_MAX_C_MB (megabytes) above that.")
    out = Path(out_dir)
    tag = data.tag
    names = {"header": f"{tag}.h", "controller": f"{tag}.c", "kernel": f"{tag}_kernel.c", "casadi": f"{tag}_casadi.c",
             "names": f"{tag}_names.h",
             "test": f"test_{tag}.c", "bench": f"bench_{tag}.c", "replay_io": "flatmpc_replay.h",
             "makefile": "Makefile", "cmake": "CMakeLists.txt", "license": "LICENSE"}
    names.update({n: n for n in kernel_templates})
    out.mkdir(parents=True, exist_ok=True)
    (out / "daqp").mkdir(exist_ok=True)
    paths: dict[str, Path] = {}
    for role, name in names.items():
        paths[role] = out / name
        paths[role].write_text(texts[role])
    for name in (*_HEADERS, *_SOURCES, "LICENSE", "README.md"):
        paths[f"daqp/{name}"] = out / "daqp" / name
        paths[f"daqp/{name}"].write_text((DAQP_DIR / name).read_text())
    return paths

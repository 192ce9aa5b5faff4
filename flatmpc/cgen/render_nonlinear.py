"""C sources of MPC-DF's step with QP rows for a nonlinear state map as a standalone library.

Call contract
-------------
``paths = write_nonlinear_sources(data, out_dir)`` (``data`` a :class:`~flatmpc.cgen.data.NonlinearExportData`)
writes into ``out_dir`` the files of :mod:`flatmpc.cgen.render_rows` with this kernel in place of the
linear one::

    <tag>.h, <tag>.c     the API (the linear rows export's, and <tag>_set_reference for a reference that
                         moves, <TAG>_NREF its values) over the kernel, the controller's
                         data as C constants (every constructor argument, every field written after
                         construction), the all-soft recovery and the fallback
    <tag>_kernel.c       one translation unit: <tag>_casadi.c, DAQP's glue, flatmpc_softqp.c,
                         flatmpc_force_qp.c, flatmpc_nl_step.c (which includes flatmpc_nl_parts.h)
    <tag>_names.h        the kernel's external C names defined to <tag>_<name> (render_rows.kernel_names_header)
    <tag>_casadi.c       the kernel's CasADi Functions (the state map's linearization, from_flat, the
                         feedback along the plan, the hold exponential, the plant's sample, the input map,
                         its linearization and its screened form)
    flatmpc_{softqp,force_qp,nl_step}.c/.h, flatmpc_nl_parts.h, daqp/, test_<tag>.c, bench_<tag>.c,
    flatmpc_replay.h, Makefile, CMakeLists.txt, LICENSE

and returns the written paths by role. Double precision only. ``init`` allocates the kernel's buffers
(:func:`flatmpc_nl_step_new`), ``step`` allocates nothing (the re-discretization beyond the generated
squarings included). The size cap of one C source (``$FLATMPC_MAX_C_MB``) applies to every text.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.cgen.data import NonlinearExportData
from flatmpc.cgen.force_qp import casadi_source
from flatmpc.cgen.nonlinear_step import FIELDS, TEXTS, _zeros_like
from flatmpc.cgen.render import _c_number
from flatmpc.cgen.render_rows import (
    DAQP_GLUE,
    _template,
    controller_placeholders,
    data_declarations,
    dimension_defines,
    fallback_functions,
    force_qp_new_call,
    kernel_and_build_texts,
    write_texts,
)
from flatmpc.errors import ConfigurationError

__all__ = ["NL_KERNEL_TEMPLATES", "render_nonlinear_sources", "write_nonlinear_sources"]

NL_KERNEL_TEMPLATES = ("flatmpc_softqp.h", "flatmpc_softqp.c", "flatmpc_force_qp.h", "flatmpc_force_qp.c", *TEXTS)
"""The kernel's flatmpc sources, copied verbatim (the order of the kernel's translation unit)."""
CASADI_NAMES = {"lin": "flatmpc_nl_lin", "ff": "flatmpc_nl_ff", "holdjac": "flatmpc_nl_holdjac",
                "hexp": "flatmpc_nl_hexp", "acc": "flatmpc_nl_acc", "accx": "flatmpc_nl_accx", "u": "flatmpc_nl_u",
                "umap": "flatmpc_nl_umap", "alpha": "flatmpc_rows_alpha"}
"""The C names the kernel calls its generated Functions by (:class:`.nonlinear_step.CompiledNonlinearStep`)."""

STEP_CALL = """  (void)flatmpc_nl_step_begin(c->k);
  c->qp_flag = (int)c->status_f[0];
  solves = (int)c->status_f[1];
  accepted = c->status_f[3] != 0.0;"""
"""The kernel's call of one step (``accepted``: re-discretized and re-condensed, ``solves``: the QP solves)."""


def _functions(data: NonlinearExportData) -> dict[str, ca.Function]:
    """The generated Functions by C name, a part the configuration lacks as zeros (as the kernel builds them)."""
    z = data.sizes
    nx, nu, nb, n_p, Np = z["nx"], z["nu"], z["n_dbar"], z["n_p"], z["Np"]
    fns = dict(data.functions)
    if fns.get("holdjac") is None:
        fns["holdjac"] = _zeros_like("nl_no_holdjac", [(nx, Np), (nu, Np), (nb, Np), (n_p, 1)],
                                     [(nu, Np), (nu, nx * Np), (nu, nb * Np)])
    if fns.get("hexp") is None:
        fns["hexp"] = _zeros_like("nl_no_hexp", [(nu, nx * Np), (nu, nb * Np), (1, 1), (1, 1), (1, 1)],
                                  [(nx, nx * Np), (nx, nu * Np), (nx, nb * Np), (nx, nb * Np), (1, Np), (1, 1)])
    if fns.get("acc") is None:
        fns["acc"] = _zeros_like("nl_no_acc", [(nx, 1), (nu, 1), (2 * nb, 1), (n_p, 1)], [(nx, 1), (nx, nx), (nx, nu)])
        fns["accx"] = _zeros_like("nl_no_accx", [(nx, 1), (nu, 1), (2 * nb, 1), (n_p, 1)], [(nx, 1)])
    return {**{CASADI_NAMES[k]: f for k, f in fns.items()}, **fallback_functions(data)}


def _kernel_unit(tag: str) -> str:
    ours = [f'#include "{n}"' for n in NL_KERNEL_TEMPLATES if n.endswith(".c")]
    return "\n".join([
        f"/* {tag}_kernel.c: MPC-DF's step with QP rows for a nonlinear state map as one translation unit: the",
        " * generated Functions, flatmpc's glue over DAQP, the soft-row QP, the actuator rows and the step",
        " * (flatmpc, MIT); DAQP's own sources (daqp/, MIT, daqp/LICENSE) are translation units of their own.",
        " * Build with -Idaqp. */",
        f'#include "{tag}_names.h"', f'#include "{tag}_casadi.c"', '#include "utils.h"',
        f'#include "daqp/{DAQP_GLUE}"', *ours, ""])


def render_nonlinear_sources(data: NonlinearExportData) -> dict[str, str]:
    """The library's texts by role (module docstring); the vendored DAQP files are not among them."""
    unknown = sorted(set(data.fields) - set(FIELDS))
    if unknown:
        raise ConfigurationError(f"export: fields {unknown} are not fields of the nonlinear-map C step "
                                 "(flatmpc.cgen.nonlinear_step.FIELDS); re-run the extraction of this flatmpc version.")
    tag, z, r = data.tag, data.sizes, data.reals
    decls = data_declarations(data)
    new = force_qp_new_call(data)
    nl_args = (f"{z['nx']}, {z['nu']}, {z['n_dbar']}, {z['n_p']}, {z['Np']}, {z['nc']}, {z['n_stages']}, "
               f"{z['n_soft']}, {tag}_a_soft, {z['iterations']}, {_c_number(r['lin_tol'])}, "
               f"{_c_number(r['hold_tol'])}, {_c_number(r['cost_scale'])}, {_c_number(r['l1'])}, "
               f"{_c_number(r['l2'])}, {z['opts']}, {z['n_hexp']}")
    puts = {k: f"  ok &= put(c->k, F_{k}, {tag}_f_{k}, {np.asarray(v).size});" for k, v in data.fields.items()}
    dims = dimension_defines(data, linear=False)
    body = (controller_placeholders(_template("nl_controller.c.in", data), data)
            .replace("@FIELD_IDS@", "\n".join(f"#define F_{n} {i}" for i, n in enumerate(FIELDS)))
            .replace("@DATA@", "\n\n".join(decls)).replace("@LOAD@", "\n".join(puts[k] for k in data.reset_fields))
            .replace("@NEW@", new).replace("@NL_NEW_ARGS@", nl_args)
            .replace("@FIELDS_INIT@", "\n".join(puts[k] for k in data.fields if k not in data.reset_fields))
            .replace("@STEP_CALL@", STEP_CALL)
            .replace("@REF_PREVIEW@", str(int(bool(data.preview and data.n_dbar))))
            .replace("@REF_HOLD@", str(int(bool("Zref" in data.fields and data.n_dbar and not data.preview))))
            .replace("@P_ARG@", f"{tag}_a_p" if z["n_p"] else "NULL"))
    n_ref = str(int(z.get("n_ref", 0)))
    texts = {"header": _template("nl_controller.h.in", data).replace("@DIMS@", dims).replace("@NREF@", n_ref),
             "controller": body.replace("@NREF@", n_ref),
             "kernel": _kernel_unit(tag),
             "casadi": ("/* Generated by flatmpc export with casadi.CodeGenerator; do not edit. */\n"
                        + casadi_source(_functions(data)))}
    texts.update(kernel_and_build_texts(data, NL_KERNEL_TEMPLATES))
    return texts


def write_nonlinear_sources(data: NonlinearExportData, out_dir: str | Path) -> dict[str, Path]:
    """Write the C library of ``data`` into ``out_dir`` (module docstring); returns paths by role."""
    return write_texts(data, render_nonlinear_sources(data), NL_KERNEL_TEMPLATES, out_dir)

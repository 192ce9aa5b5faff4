"""The step kernels' flatmpc templates as texts of a library build, and the cached objects they compile into.

Call contract
-------------
``template(name) -> str`` is the file ``templates/<name>`` as a text of the library's translation unit
(:func:`flatmpc.compiled.codegen.one_translation_unit`), marked (:mod:`flatmpc.compiled.objects`) so that
the build compiles it apart from the library's generated functions, into a separately cached object:

==================  ===================================================  ==========================
object              sources                                              its unit (and its key) holds
==================  ===================================================  ==========================
``flatmpc_qp``      ``flatmpc_softqp.c``, ``flatmpc_force_qp.c``          DAQP's headers and theirs:
                                                                         one object per machine
``flatmpc_condense``  ``flatmpc_condense.c``                             the sizes: one per
                                                                         (nx, nu, n_dbar)
``flatmpc_rows``    ``flatmpc_residual.c``, ``flatmpc_rows_ref.c``,       the sizes and every
                    ``flatmpc_rows_step.c``                              header above
==================  ===================================================  ==========================

A header is marked with its group (``"qp"``, ``"condense"``, ``"rows"``); ``sizes(text)`` marks the
``#define FLATMPC_CD_*`` lines (group ``"sizes"``); DAQP's headers are group ``"daqp"``
(:func:`flatmpc.cgen.daqp_c.daqp_texts`). A file without an entry here comes back unmarked: it stays
in the library's own unit. The marks are C comments, so the joined text is the same C program, the one
``flatmpc export`` writes as files.

Why: the templates do not depend on the generated functions (they declare the entry points they call),
so a library's generated part (about 0.6 s of -O1 for the quarter car's step at Np 200) and the
templates (2.8 s, the condensing 1.8 s of it; gcc 12, the shared 2-core AMD EPYC) compile on both
cores at once, and a second controller of the same sizes (another horizon, other weights or limits)
compiles only its generated part.
"""

from __future__ import annotations

from flatmpc.compiled.objects import object_headers, separate_object

__all__ = ["HEADER_GROUPS", "OBJECTS", "sizes", "template"]

HEADER_GROUPS = {"flatmpc_softqp.h": "qp", "flatmpc_force_qp.h": "qp", "flatmpc_condense.h": "condense",
                 "flatmpc_residual.h": "rows", "flatmpc_clock.h": "rows", "flatmpc_rows_ref.h": "rows",
                 "flatmpc_rows_step.h": "rows"}
"""The templates' headers and their groups (module docstring)."""

_QP = ("daqp", "qp")
OBJECTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "flatmpc_softqp.c": ("flatmpc_qp", _QP),
    "flatmpc_force_qp.c": ("flatmpc_qp", _QP),
    "flatmpc_condense.c": ("flatmpc_condense", ("sizes", "condense")),
    "flatmpc_residual.c": ("flatmpc_rows", (*_QP, "sizes", "condense", "rows")),
    "flatmpc_rows_ref.c": ("flatmpc_rows", (*_QP, "sizes", "condense", "rows")),
    "flatmpc_rows_step.c": ("flatmpc_rows", (*_QP, "sizes", "condense", "rows")),
}
"""The templates' sources: ``(object, the header groups its unit takes)`` (module docstring)."""


def template(name: str) -> str:
    """The template ``name`` as a marked text of a library build (module docstring)."""
    from flatmpc.cgen.render import TEMPLATES

    text = (TEMPLATES / name).read_text()
    if name in HEADER_GROUPS:
        return object_headers(text, HEADER_GROUPS[name])
    if name in OBJECTS:
        obj, groups = OBJECTS[name]
        return separate_object(obj, text, groups)
    return text


def sizes(text: str) -> str:
    """``text`` (the ``#define FLATMPC_CD_*`` lines) marked as the header group ``"sizes"``."""
    return object_headers(text, "sizes")

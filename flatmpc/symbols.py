"""Checks on the CasADi symbols and expressions a :class:`~flatmpc.system.FlatSystem` is declared with.

Call contract
-------------
* ``_NAME_RE``: an identifier (letters, digits, underscore, not starting with a digit): every
  symbol, system, output and quantity name.
* ``_check_scalar_symbol(sym, where) -> sym``: a scalar ``casadi.SX`` pure symbol (shape (1, 1))
  with an identifier name, else DimensionError / ConfigurationError naming ``where``.
* ``_vec(exprs, where) -> casadi.SX`` of shape (n, 1): a vector expression, or a sequence of
  scalar expressions and numbers stacked (shape (0, 1) when empty).
* ``_check_constants(expr, args, where, rows)``: ConfigurationError when row i of ``expr`` (named
  ``rows[i]``) holds a nan or inf constant.
* ``_check_free(expr, allowed, where)``: ConfigurationError when ``expr`` depends on a symbol
  outside ``allowed`` (an SX vector of the declared symbols).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import casadi as ca
import numpy as np

from flatmpc.errors import ConfigurationError, DimensionError

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_scalar_symbol(sym: object, where: str) -> ca.SX:
    if not isinstance(sym, ca.SX):
        raise DimensionError(
            f"{where}: expected a scalar casadi.SX symbol, received {type(sym).__name__}. "
            "Create it with casadi.SX.sym('name')."
        )
    if sym.shape != (1, 1) or not sym.is_symbolic():
        raise DimensionError(
            f"{where}: expected a scalar casadi.SX symbol (shape (1, 1)), received an expression "
            f"of shape {sym.shape}{'' if sym.is_symbolic() else ' that is not a pure symbol'}. "
            "Declare one SX.sym per scalar signal."
        )
    name = sym.name()
    if not _NAME_RE.match(name):
        raise ConfigurationError(
            f"{where}: symbol name {name!r} is not an identifier (letters, digits, underscore). "
            "Rename the symbol."
        )
    return sym


def _vec(exprs: Sequence[ca.SX] | ca.SX, where: str) -> ca.SX:
    if isinstance(exprs, ca.SX):
        if exprs.shape[1] != 1 and exprs.shape[0] != 1:
            raise DimensionError(f"{where}: expected a vector expression, received shape {exprs.shape}.")
        return ca.vec(exprs)
    items = []
    for i, e in enumerate(exprs):
        if isinstance(e, (int, float)):
            e = ca.SX(float(e))
        if not isinstance(e, ca.SX):
            raise DimensionError(f"{where}[{i}]: expected a casadi.SX expression, received {type(e).__name__}.")
        if e.shape != (1, 1):
            raise DimensionError(f"{where}[{i}]: expected a scalar expression, received shape {e.shape}.")
        items.append(e)
    return ca.vertcat(*items) if items else ca.SX(0, 1)


def _check_constants(expr: ca.SX, args: ca.SX, where: str, rows: Sequence[str]) -> None:
    """ConfigurationError when a row of ``expr`` holds a nan or inf constant (e.g. ``m = float("nan")``)."""
    for i, row in enumerate(rows):
        fn = ca.Function("chk", [args], [expr[i]])
        for k in range(fn.n_instructions()):
            if fn.instruction_id(k) == ca.OP_CONST and not np.isfinite(fn.instruction_constant(k)):
                raise ConfigurationError(
                    f"{where}: the expression of {row} holds the constant {fn.instruction_constant(k)}; expected "
                    "finite constants. Check the model's numeric values (a nan or inf in a constant, or a "
                    "division by zero of constants), or make the value a Parameter. A function of Python's "
                    "math module (or numpy's) applied to a CasADi symbol also gives nan, e.g. math.exp(x): "
                    "use CasADi's (ca.exp, ca.sqrt, ca.tanh, ...)."
                )


def _check_free(expr: ca.SX, allowed: ca.SX, where: str) -> None:
    """ConfigurationError when ``expr`` depends on a symbol that is not in ``allowed``."""
    free = ca.symvar(expr)
    allowed_ids = {s.__hash__() for s in ca.symvar(allowed)} if allowed.numel() else set()
    unknown = [str(s) for s in free if s.__hash__() not in allowed_ids]
    if unknown:
        raise ConfigurationError(
            f"{where}: depends on undeclared symbols {unknown}. Declare each as a state, input, "
            "disturbance or parameter."
        )

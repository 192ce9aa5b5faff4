"""Parse a candidate flat output written as text (``"ms*zs + mu*zu"``) into a CasADi expression.

Allowed: numbers, the system's state, disturbance and parameter names, ``+ - * / **``,
parentheses and the functions ``sin cos tan asin acos atan atan2 sinh cosh tanh exp log sqrt
fabs abs``. Nothing is evaluated as Python: the text is walked as a syntax tree.
"""

from __future__ import annotations

import ast
from collections.abc import Callable

import casadi as ca

from flatmpc.errors import ConfigurationError, UnknownOptionError
from flatmpc.system import FlatSystem

__all__ = ["parse_expression"]

_FUNCS: dict[str, Callable[..., ca.SX]] = {
    "sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "asin": ca.asin, "acos": ca.acos, "atan": ca.atan,
    "atan2": ca.atan2, "sinh": ca.sinh, "cosh": ca.cosh, "tanh": ca.tanh, "exp": ca.exp, "log": ca.log,
    "sqrt": ca.sqrt, "fabs": ca.fabs, "abs": ca.fabs,
}
_BIN = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
        ast.Div: lambda a, b: a / b, ast.Pow: lambda a, b: a**b}


def parse_expression(text: str, system: FlatSystem) -> ca.SX:
    """``text`` as a scalar SX expression in ``system``'s symbols (module docstring).

    Raises
    ------
    ConfigurationError
        The text is not an expression of the allowed form.
    UnknownOptionError
        A name is not a state, disturbance or parameter of ``system`` (inputs are refused: a flat
        output does not depend on u).
    """
    symbols = {s.name: s.symbol for s in (*system.states, *system.disturbances, *system.parameters)}
    try:
        tree = ast.parse(str(text).strip(), mode="eval")
    except SyntaxError:
        raise ConfigurationError(
            f"output expression {text!r}: not an expression; write e.g. 'ms*zs + mu*zu' with the state, disturbance "
            "and parameter names, numbers, + - * / ** and functions such as sin()."
        ) from None

    def walk(node: ast.AST) -> ca.SX:
        if isinstance(node, ast.Expression):
            return walk(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
            return ca.SX(float(node.value))
        if isinstance(node, ast.Name):
            if node.id in symbols:
                return symbols[node.id]
            hint = ("a flat output does not depend on the inputs." if node.id in system.input_names
                    else "use the state, disturbance and parameter names.")
            raise UnknownOptionError("name in the output expression", node.id, list(symbols), hint=hint)
        if isinstance(node, ast.BinOp) and type(node.op) in _BIN:
            return _BIN[type(node.op)](walk(node.left), walk(node.right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            val = walk(node.operand)
            return -val if isinstance(node.op, ast.USub) else val
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCS
                and not node.keywords):
            return _FUNCS[node.func.id](*(walk(a) for a in node.args))
        what = ast.unparse(node) if hasattr(ast, "unparse") else type(node).__name__
        raise ConfigurationError(
            f"output expression {text!r}: {what!r} is not allowed; use numbers, names, + - * / **, parentheses and "
            f"the functions {', '.join(sorted(_FUNCS))}."
        )

    try:
        return walk(tree)
    except TypeError as exc:  # wrong number of function arguments
        raise ConfigurationError(f"output expression {text!r}: {exc}; e.g. atan2(y, x) takes two arguments.") from None

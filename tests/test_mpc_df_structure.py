"""MPC-DF's state has one owner each (controllers/mpc_df/controller.py's docstring), checked on the source.

The controller's attributes are assigned in controller.py only (its constructor and reset); the parts
that contribute behaviour (the C step around its call, the nonlinear path, the plan's application, the
consumers of the running prediction, the inspection) are module functions of the controller, bound as
its methods, that read its owners and call their methods. The controller has no base class. The owners
(RunningPrediction, QPRows, RunningHessian, the frozen Workspace and StepFunction) are written only by
their own modules. A new assignment in the wrong place fails here with its file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import flatmpc.controllers.mpc_df as pkg

PKG = Path(pkg.__file__).parent
CONTROLLER_NAMES = {"self", "ctrl", "c", "controller"}
OWNERS = {"pred": "prediction.py", "rows": "rows.py", "hess": "hessian.py", "ws": "state.py", "_sf": "hot_path.py"}


def _targets(node: ast.AST) -> list[ast.expr]:
    if isinstance(node, ast.Assign):
        out: list[ast.expr] = []
        for t in node.targets:
            out.extend(t.elts if isinstance(t, ast.Tuple) else [t])
        return out
    if isinstance(node, (ast.AugAssign, ast.AnnAssign)):
        return [node.target]
    return []


def _assigned(tree: ast.AST, names: set[str]) -> list[tuple[int, str]]:
    """(line, 'name.attr') for every assignment to an attribute of one of ``names``."""
    found = []
    for node in ast.walk(tree):
        for t in _targets(node):
            if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id in names:
                found.append((t.lineno, f"{t.value.id}.{t.attr}"))
    return found


def _controller_functions(tree: ast.AST) -> list[tuple[ast.FunctionDef, str]]:
    """Every function (module level or method) with a parameter that is a controller by the package's naming
    (``ctrl``, ``c``, ``controller``), with that parameter's name."""
    return [(f, a.arg) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
            for a in f.args.args if a.arg in CONTROLLER_NAMES - {"self"}]


def test_only_controller_py_assigns_the_controllers_attributes() -> None:
    bad = []
    for path in sorted(PKG.glob("*.py")):
        if path.name == "controller.py":
            continue
        tree = ast.parse(path.read_text())
        for cls in (n for n in tree.body if isinstance(n, ast.ClassDef) and n.name.endswith("Mixin")):
            bad += [f"{path.name}:{line} {what}" for line, what in _assigned(cls, {"self"})]
        for f, name in _controller_functions(tree):
            bad += [f"{path.name}:{line} {what}" for line, what in _assigned(f, {name})]
    assert not bad, "assignments to the controller's attributes outside controller.py:\n" + "\n".join(bad)


def test_the_owners_are_written_only_by_their_own_modules() -> None:
    bad = []
    for path in sorted(PKG.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            for t in _targets(node):
                # <controller>.<owner>.<attr> = ...
                if (isinstance(t, ast.Attribute) and isinstance(t.value, ast.Attribute)
                        and isinstance(t.value.value, ast.Name) and t.value.value.id in CONTROLLER_NAMES
                        and t.value.attr in OWNERS and OWNERS[t.value.attr] != path.name):
                    bad.append(f"{path.name}:{t.lineno} {t.value.value.id}.{t.value.attr}.{t.attr}")
    assert not bad, "an owner written from outside its module:\n" + "\n".join(bad)


def test_the_controller_is_one_class_with_its_parts_bound_by_name() -> None:
    from flatmpc.controllers.mpc_df import MPCDFController, apply, inspection

    assert MPCDFController.__bases__ == (object,)
    assert MPCDFController._apply is apply.apply_result and MPCDFController.describe is inspection.describe


def test_the_check_finds_a_planted_assignment() -> None:
    """The checks themselves: an assignment of each kind is found."""
    mixin = ast.parse("class XMixin:\n    def f(self):\n        self.a = 1\n        self.state.k = 2\n")
    assert _assigned(mixin, {"self"}) == [(3, "self.a")]
    fn = ast.parse("def g(ctrl, x):\n    ctrl.b, y = x, 1\n    ctrl.ws.plan[:] = x\n")
    ((f, name),) = _controller_functions(fn)
    assert _assigned(f, {name}) == [(2, "ctrl.b")]

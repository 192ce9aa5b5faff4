"""The layer table of DEVELOPING.md, enforced on the imports of flatmpc's modules.

Every module under ``flatmpc/`` that a row of the table names (by file or by package folder, the
longest match) may import only from its own row and the rows above it: each ``import`` and
``from ... import`` anywhere in the module (top level, inside functions, under TYPE_CHECKING),
relative ones resolved. Modules no row names (``flatmpc/__init__.py``, ``experiment.py``,
``compare.py``, ...) are neither checked nor judged as targets. The few crossings that predate this
test are listed in ``KNOWN`` with their reason: a new one fails (move the row, move the code, or add
it to ``KNOWN`` with the reason), and so does an entry that no longer occurs while both of its modules
are in the table (drop it from the list).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

KNOWN = {
    ("flatmpc/controllers/nmpc/disturbance.py", "flatmpc.simulation.integrator"):
        "the RK4 integrator is shared with NMPC (DEVELOPING.md's simulation row says so)",
    ("flatmpc/controllers/nmpc/transcription.py", "flatmpc.simulation.integrator"):
        "the RK4 integrator is shared with NMPC (DEVELOPING.md's simulation row says so)",
    ("flatmpc/references/base.py", "flatmpc.compiled.fast"): "a reference's mapped evaluation on the hot path",
    ("flatmpc/scenario.py", "flatmpc.flatness.maps"): "a scenario resolves limits on the flat outputs",
    ("flatmpc/scenario.py", "flatmpc.roads.base"): "a scenario names its road",
    ("flatmpc/estimation/model.py", "flatmpc.simulation.integrator"):
        "the estimator's model integrates as the plant does (lazy, as NMPC; the estimation row says so)",
    ("flatmpc/estimation/model.py", "flatmpc.simulation.plant"):
        "the estimator's model holds the input as the plant does (lazy; the estimation row says so)",
    ("flatmpc/system.py", "flatmpc.sensors"): "to review: FlatSystem declares sensors; their row sits below system",
}
"""(importing module, imported module): crossings upward that predate the test, with why."""


def _table() -> tuple[list[str], list[tuple[str, int]]]:
    """The layers' names top to bottom and (path prefix or file, layer index) for the paths under flatmpc/."""
    names, paths = [], []
    for line in (ROOT / "DEVELOPING.md").read_text().splitlines():
        m = re.match(r"^\| ([^|]+) \| ([^|]+) \| ", line)
        if not m or m.group(1).strip() in ("layer", "---"):
            continue
        names.append(m.group(1).strip())
        for p in re.findall(r"`([^`]+)`", m.group(2)):
            if p.startswith("flatmpc/"):
                paths.append((p.split("<")[0], len(names) - 1))  # flatmpc/cli/<command>.py: the folder
    return names, paths


NAMES, PATHS = _table()


def _layer(rel: str) -> int | None:
    best = None
    for p, i in PATHS:
        if rel == p or (p.endswith("/") and rel.startswith(p)):
            if best is None or len(p) > len(best[0]):
                best = (p, i)
    return None if best is None else best[1]


def _module_file(module: str) -> str | None:
    """The file of a dotted module under the repository (a package's __init__.py), or None."""
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        base = ROOT.joinpath(*parts[:k])
        if (base / "__init__.py").exists():
            return (base / "__init__.py").relative_to(ROOT).as_posix()
        if base.with_suffix(".py").exists():
            return base.with_suffix(".py").relative_to(ROOT).as_posix()
    return None


def _imports(path: Path) -> list[tuple[int, str]]:
    rel = path.relative_to(ROOT)
    package = list(rel.with_suffix("").parts)
    if rel.name != "__init__.py":
        package = package[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                out.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
            elif node.module:
                out.append((node.lineno, node.module))
    return [(n, m) for n, m in out if m == "flatmpc" or m.startswith("flatmpc.")]


def _crossings() -> list[tuple[str, int, str, str, str]]:
    found = []
    for path in sorted((ROOT / "flatmpc").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        here = _layer(rel)
        if here is None:
            continue
        for line, module in _imports(path):
            target = _module_file(module)
            there = None if target is None else _layer(target)
            if there is not None and there > here:
                found.append((rel, line, module, NAMES[here], NAMES[there]))
    return found


def test_the_table_names_the_layers_this_test_guards():
    for folder in ("compiled", "cgen", "qp", "controllers", "export"):
        assert _layer(f"flatmpc/{folder}/__init__.py") is not None, f"flatmpc/{folder}/ is in no row of the table"
    assert _layer("flatmpc/cgen/render.py") < _layer("flatmpc/controllers/base.py") < _layer("flatmpc/export/build.py")


def test_no_module_imports_a_layer_below_its_own():
    found = _crossings()
    new = [f"{rel}:{line} ({here}) imports {module} ({there})" for rel, line, module, here, there in found
           if (rel, module) not in KNOWN]
    assert not new, "imports against DEVELOPING.md's layer table:\n" + "\n".join(new)
    judged = {(rel, module) for rel, module in KNOWN
              if _layer(rel) is not None and _layer(_module_file(module) or "") is not None}
    stale = judged - {(rel, module) for rel, _, module, _, _ in found}
    assert not stale, f"no longer imported, drop from KNOWN: {sorted(stale)}"


def test_the_code_generator_sits_between_the_controllers_and_the_export():
    """The C step (controllers) and ``flatmpc export`` share flatmpc.cgen; no path leads from the controllers
    to the export, nor from the generator to either."""
    for path in sorted((ROOT / "flatmpc" / "controllers").rglob("*.py")):
        assert not [m for _, m in _imports(path) if m.startswith("flatmpc.export")], path
    for path in sorted((ROOT / "flatmpc" / "cgen").rglob("*.py")):
        assert not [m for _, m in _imports(path) if m.startswith(("flatmpc.export", "flatmpc.controllers"))], path

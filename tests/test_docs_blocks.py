"""Every code block of README.md and docs/*.md runs as written.

Each Python block is self-contained: every name it uses is imported or defined in the block itself
(checked for every block, fast), and it runs on its own in a fresh namespace, in a folder holding
the model files the page writes out (a block whose first line is ``# NAME.py: ...`` is such a file,
saved as ``NAME.py``). Blocks that take long are marked slow; blocks that need a cluster are checked
for names only. TOML blocks are sweep specs and load as such. docs/analyze.md has its own test
(``tests/test_docs_analyze.py``, which also checks what each block prints); the C block of
docs/export_c.md is compiled by ``tests/test_export_docs.py``.
"""

from __future__ import annotations

import ast
import builtins
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "analyze.md")]
if not (ROOT / "docs").is_dir():  # an sdist ships tests without docs/
    pytest.skip("docs/ is not in this source tree", allow_module_level=True)
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", flags=re.S | re.M)
FILE_BLOCK = re.compile(r"#\s*([\w/]+\.py):")

SLOW: set[tuple[str, int]] = set()
"""(page, index among its Python blocks) of blocks over ~20 s, run with ``-m slow``. None today: the
longest (README.md's two_tank with NMPC-IPOPT, the motor's compare, export_c.md's export and
build) take 1.5-4.5 s each, also on an empty compile cache."""
CLUSTER = {  # blocks that need a running SLURM or Kubernetes cluster: names checked, not run
    ("README.md", 3): "a SLURM cluster (dask-jobqueue)",
    ("README.md", 4): "a Kubernetes cluster with the Dask operator",
}


def _blocks(lang: str) -> list[tuple[str, int, str]]:
    out = []
    for page in PAGES:
        found = [body for kind, body in FENCE.findall(page.read_text()) if kind == lang]
        out += [(page.name, i, body) for i, body in enumerate(found)]
    return out


PY = _blocks("python")
FILES = {(p, i): FILE_BLOCK.match(b.lstrip()).group(1) for p, i, b in PY if FILE_BLOCK.match(b.lstrip())}
RUNNABLE = [(p, i, b) for p, i, b in PY if (p, i) not in FILES]


def _free_names(code: str) -> set[str]:
    """Names the block reads but never binds (imports, assignments, defs, loop and with targets)."""
    tree = ast.parse(code)
    bound: set[str] = set()
    loaded: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            bound |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            bound.add(node.name)
            bound |= {a.arg for a in ast.walk(node.args) if isinstance(a, ast.arg)} if hasattr(node, "args") else set()
        elif isinstance(node, ast.Name):
            (bound if isinstance(node.ctx, (ast.Store, ast.Del)) else loaded).add(node.id)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
    return loaded - bound - set(dir(builtins))


def _label(case: tuple[str, int, str]) -> str:
    return f"{case[0]}[{case[1]}]"


@pytest.mark.parametrize("case", PY, ids=_label)
def test_block_uses_only_its_own_names(case: tuple[str, int, str]) -> None:
    page, i, code = case
    free = _free_names(code)
    assert not free, f"{page} Python block {i} uses {sorted(free)} without importing or defining them"


def _params() -> list:
    out = []
    for case in RUNNABLE:
        key = case[:2]
        marks = [pytest.mark.slow] if key in SLOW else []
        if key in CLUSTER:
            marks.append(pytest.mark.skip(reason=f"needs {CLUSTER[key]}"))
        out.append(pytest.param(case, marks=marks, id=_label(case)))
    return out


@pytest.fixture()
def page_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A working folder holding every model file the pages write out, and the sweep spec of README.md."""
    for (page, i), name in FILES.items():
        code = next(b for p, j, b in PY if (p, j) == (page, i))
        target = tmp_path / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(code)
    toml = [b for p, _, b in _blocks("toml") if p == "README.md"]
    if toml:
        (tmp_path / "mc.toml").write_text(toml[0])
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    return tmp_path


@pytest.mark.parametrize("case", _params())
def test_block_runs(case: tuple[str, int, str], page_folder: Path) -> None:
    page, i, code = case
    exec(compile(code, f"{page}[python block {i}]", "exec"), {"__name__": "__doc_example__"})


def test_readme_sweep_spec_loads(page_folder: Path) -> None:
    from flatmpc.sweep import load_spec

    spec = load_spec(page_folder / "mc.toml")
    assert spec.model == "quarter_car" and list(spec.controllers) == ["mpc-df", "dfff", "lqr"]


def test_every_page_has_blocks_and_file_blocks_are_found() -> None:
    assert len(RUNNABLE) >= 8 and ("define_your_own_system.md", 0) in FILES


def test_the_engine_comment_lists_what_the_block_prints(page_folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    page, i, code = next(c for c in RUNNABLE if "c.engine, c.solver_name, c.engine_reason" in c[2])
    exec(compile(code, f"{page}[python block {i}]", "exec"), {"__name__": "__doc_example__"})
    engine, solver, *why = capsys.readouterr().out.splitlines()[0].split(" ", 2)
    comment = next(line for line in code.splitlines() if "c.engine_reason)" in line).split("#", 1)[1]
    assert f'"{engine}" "{solver}" ' + ("None" if why == ["None"] else '"<why>"') in comment, (engine, solver, why)

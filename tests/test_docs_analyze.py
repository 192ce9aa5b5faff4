"""docs/analyze.md: every Python code block runs as it stands (each is self-contained)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "analyze.md"
if not DOC.is_file():  # an sdist ships tests without docs/
    pytest.skip("docs/analyze.md is not in this source tree", allow_module_level=True)
BLOCKS = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
EXPECTED = [  # what each block's comments promise, in page order
    ["(2,)", "True", "('zs + 0.133103*zu',)", "(4,) True"],
    ["(3, 1)", "('p', 'T')", "(2, 1) False"],
    ["False", "G_1 is not involutive: [g_u1, g_u2]", "{'u1': 1}"],
    ["False (2, 2)", "{'T': 2}", "(4, 4) ('x', 'vx', 'y', 'vy', 'th', 'w', 'T', 'T_dot')"],
]


def test_the_page_has_worked_examples() -> None:
    assert len(BLOCKS) == len(EXPECTED)


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_code_block_runs(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    exec(compile(BLOCKS[index], f"{DOC.name}[block {index}]", "exec"), {"__name__": "__doc_example__"})
    out = capsys.readouterr().out
    for needle in EXPECTED[index]:
        assert needle in out, (needle, out)


def test_the_printed_summary_is_what_the_command_prints(capsys: pytest.CaptureFixture[str]) -> None:
    from flatmpc.cli import main

    text = DOC.read_text()
    command = text.split("```\nflatmpc ", 1)[1].split("\n", 1)[0].split()
    shown = text.split("prints (abridged):\n\n```\n", 1)[1].split("```", 1)[0]
    assert main(command) == 0
    out = capsys.readouterr().out
    for line in shown.splitlines():
        assert line.split("...")[0].rstrip(" ;.") in out, line

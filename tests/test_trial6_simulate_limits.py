"""``flatmpc simulate`` says, for every limit of the run, how many samples went beyond it and by how much.

A soft state limit given with ``--limit`` left no trace in simulate's output (only ``compare`` had the
rows), so a user could not tell whether it held.
"""

import re

import pytest

from flatmpc.cli import main


def test_every_limit_has_its_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", "--model", "quarter_car", "--scenario", "highway_bump", "--controller", "dfff",
               "--duration", "0.3", "--limit", "zs=-0.001:0.001"])
    out = capsys.readouterr().out
    assert rc == 0
    lines = {m.group(1): m for m in re.finditer(
        r"^limit (\w+) in \[[^\]]+\] \S* \((hard|soft)\): (\d+) of (\d+) samples beyond it, largest excess (\S+)",
        out, re.M)}
    assert "zs" in lines and lines["zs"].group(2) == "soft", out
    assert int(lines["zs"].group(3)) > 0 and float(lines["zs"].group(5)) > 0.0  # 1 mm is tighter than the bump
    assert any(m.group(2) == "hard" for m in lines.values()), out

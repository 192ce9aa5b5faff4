"""Fault injection, output targets: a folder the permission bits call writable but whose filesystem
refuses files (the kernel's process pseudo-filesystem) is refused before any work, with nothing left.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from flatmpc.cli import main
from flatmpc.errors import FileError
from flatmpc.simulation.files import check_output_dir, check_output_file

linux_proc = pytest.mark.skipif(not (sys.platform.startswith("linux") and os.access("/proc", os.W_OK | os.X_OK)),
                                reason="needs /proc that the permission bits call writable")


@linux_proc
@pytest.mark.parametrize("target", ["/proc/self/fd", "/proc/flatmpc_out", "/proc/flatmpc_out/deeper",
                                    "/proc/self/fd/flatmpc_out"])
def test_pseudo_filesystem_is_refused_by_the_check(target: str) -> None:
    with pytest.raises(FileError, match="cannot be created in"):
        check_output_dir(target)
    with pytest.raises(FileError, match="cannot be created in"):
        check_output_file(Path(target) / "r.csv")


@linux_proc
@pytest.mark.parametrize("target", ["/proc/self/fd", "/proc/flatmpc_reproduction"])
def test_reproduce_into_proc_fails_before_any_run(capsys: pytest.CaptureFixture[str], target: str) -> None:
    t0 = time.perf_counter()
    code = main(["reproduce", "--duration", "0.5", "--out", target])
    out, err = capsys.readouterr()
    assert code == 1
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "FileError" in lines[0] and "/proc" in lines[0], err
    assert len(out.splitlines()) <= 1  # the title only: no run started
    assert time.perf_counter() - t0 < 10


def test_the_probe_leaves_nothing(tmp_path: Path) -> None:
    check_output_dir(tmp_path)
    check_output_dir(tmp_path / "new" / "deeper")
    check_output_file(tmp_path / "r.csv")
    assert list(tmp_path.iterdir()) == []

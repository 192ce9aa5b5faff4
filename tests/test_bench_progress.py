"""A bench's long run says where it stands, through the redirect that keeps C solvers' printf off the output."""

from __future__ import annotations

import os

import pytest

from flatmpc.bench import run_bench
from flatmpc.bench.rows import stdout_to_devnull
from flatmpc.simulation import progress as loop_progress


def test_the_redirect_passes_a_progress_line_through(capfd: pytest.CaptureFixture[str]) -> None:
    def to_fd(line: str) -> None:  # what print does on a terminal: write to file descriptor 1
        os.write(1, f"{line}\n".encode())

    with stdout_to_devnull(True) as quiet:
        os.write(1, b"a solver's printf\n")
        quiet.say(to_fd, "the progress line")
        os.write(1, b"more printf\n")
    to_fd("after")
    assert capfd.readouterr().out == "the progress line\nafter\n"


def test_a_bench_run_reports_its_progress(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(loop_progress, "FIRST_REPORT", 0.0)  # report from the first step on
    monkeypatch.setattr(loop_progress, "REPORT_EVERY", 1e9)
    lines: list[str] = []
    run_bench(["passive"], model="two_link_arm", steps=50, repeat=1, warmup=5, progress=lines.append)
    said = [ln for ln in lines if "step " in ln and " of 50 " in ln]
    assert said and said[0].lstrip().startswith("passive: step 1 of 50")

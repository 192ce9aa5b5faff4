"""``flatmpc derive``: summary and exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flatmpc.cli import main


def test_derive_bundled_name_prints_the_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["derive", "quarter_car"]) == 0
    out = capsys.readouterr().out
    assert "flatness maps of 'quarter_car'" in out
    assert "relative degree 4" in out and "zr, zr_d1, zr_d2" in out and "PASSED" in out


def test_derive_model_path(
    repo_root: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(repo_root)
    assert main(["derive", "models/flexible_joint.py", "--samples", "16", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    assert "flatness maps of 'flexible_joint'" in out
    assert "nonlinear" in out and "block-triangular solve" in out
    assert "16 Sobol samples and a local search, seed 4" in out


def test_derive_unknown_model_exits_2_with_the_bundled_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["derive", "no_such_model"]) == 2
    err = capsys.readouterr().err
    assert "unknown model 'no_such_model'" in err
    for name in ("flexible_joint", "quarter_car", "two_link_arm"):
        assert name in err


def test_derive_bad_sample_count_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["derive", "quarter_car", "--samples", "0"])
    assert info.value.code == 2
    assert "expected a positive integer, received '0'" in capsys.readouterr().err


def test_derive_strict_fails_when_verification_fails(capsys: pytest.CaptureFixture[str]) -> None:
    # a tolerance below the achievable round-trip error makes the verification fail
    assert main(["derive", "flexible_joint", "--tol", "1e-30", "--strict"]) == 1
    assert "FAILED" in capsys.readouterr().out


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_python_dash_m_flatmpc_derive(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "flatmpc", "derive", "two_link_arm"], cwd=tmp_path, capture_output=True, text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "relative degree 2" in proc.stdout and "two_link_arm" in proc.stdout


def test_derive_says_on_stderr_when_the_verification_failed_without_strict(capsys: pytest.CaptureFixture[str]) -> None:
    # the same unreachable tolerance without --strict: exit 0, and one warning line saying so
    assert main(["derive", "flexible_joint", "--tol", "1e-30"]) == 0
    captured = capsys.readouterr()
    assert "FAILED" in captured.out
    (line,) = captured.err.strip().splitlines()
    assert line.startswith("warning: the verification FAILED") and "--strict" in line
    assert main(["derive", "flexible_joint"]) == 0
    assert capsys.readouterr().err == ""

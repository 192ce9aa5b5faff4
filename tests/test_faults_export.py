"""Fault injection, ``flatmpc export``: a full disk leaves nothing partial (the sources are written into a
temporary folder and moved into place), a C source over the size cap is refused before anything is
written (the estimate in the message), and ``--require-qp`` without ``--check`` is a usage error.
"""

from __future__ import annotations

import errno
import os
import pathlib
import time
from pathlib import Path

import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc.cli import main


@pytest.fixture()
def model(tmp_path: Path) -> Path:
    return write_model(tmp_path, MODEL_SRC_NO_D)


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, list[str]]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, [line for line in err.splitlines() if line.strip()]


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("existing", [False, True])
def test_full_disk_leaves_no_partial_export(model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch, existing: bool) -> None:
    out = tmp_path / "lib"
    if existing:
        out.mkdir()
        (out / "notes.txt").write_text("the user's file")
        assert main(["export", str(model), "--out", str(out), "--no-replay"]) == 0
        capsys.readouterr()
    before = _tree(out) if existing else None
    real = pathlib.Path.write_text
    calls = []

    def full_disk(self: Path, *args: object, **kwargs: object) -> int:
        calls.append(self.name)
        if len(calls) == 7:  # the 7th source: created, then the disk is full
            real(self, "")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(pathlib.Path, "write_text", full_disk)
    code, _, err = _cli(capsys, "export", str(model), "--out", str(out), "--no-replay")
    monkeypatch.undo()
    assert len(calls) == 7
    assert code == 1 and len(err) == 1 and "No space left on device" in err[0] and "nothing was written" in err[0], err
    if existing:
        assert _tree(out) == before  # the earlier export and the user's file, intact; no temporary folder
        assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []
    else:
        assert not out.exists()


def test_export_over_the_size_cap_is_refused_before_writing(model: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str],
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLATMPC_FAST_MODE", "buffer")  # the controller's own build: no compiler in this test
    monkeypatch.setenv("FLATMPC_MAX_C_MB", "0.5")  # the bent spring at Np = 60: a 1.5 MB CasADi source
    out = tmp_path / "lib"
    t0 = time.perf_counter()
    code, stdout, err = _cli(capsys, "export", str(model), "--out", str(out), "--set", "Np=60")
    assert time.perf_counter() - t0 < 20  # no source is generated
    assert code == 1 and len(err) == 1, err
    assert "estimated size of mpcdf_bent_spring_casadi.c" in err[0] and "over the size cap of 0.5 MB" in err[0]
    assert "Np = 60" in err[0]
    assert stdout == "" and not out.exists()


def test_a_large_export_says_its_estimate_first(model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from flatmpc import notes

    notes.forget()
    monkeypatch.setenv("FLATMPC_FAST_MODE", "buffer")
    code, _, err = _cli(capsys, "export", str(model), "--out", str(tmp_path / "lib"), "--set", "Np=60",
                        "--no-replay")
    assert code == 0, err
    assert len(err) == 1 and err[0].startswith("note: export: mpcdf_bent_spring_casadi.c will be about"), err
    size = (tmp_path / "lib" / "mpcdf_bent_spring_casadi.c").stat().st_size
    estimate = float(err[0].split("about ")[1].split(" MB")[0]) * 1e6
    assert 0.7 < size / estimate < 1.4


def test_require_qp_without_check_is_a_usage_error(model: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, err = _cli(capsys, "export", str(model), "--out", str(tmp_path / "lib"), "--require-qp")
    assert code == 2 and len(err) == 1 and "--require-qp" in err[0] and "--check" in err[0], err
    assert stdout == "" and not (tmp_path / "lib").exists()

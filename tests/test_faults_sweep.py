"""Fault injection, sweeps: a resume with a changed spec, a scheduler that never answers, an
output that is a file, a sweep too large to expand.

Serial runs (no Dask) on the own flat test system of ``tests/test_sweep_system.py``, short.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from flatmpc.cli import main
from flatmpc.sweep import SpecError, load_spec, run_sweep
from flatmpc.sweep import runner as sweep_runner

OWN_MODEL = Path(__file__).with_name("test_sweep_system.py")

SPEC = f"""
model = "{OWN_MODEL.as_posix()}"
controllers = ["dfff"]
seed = 1
duration = 0.2

[reference]
y = 0.3
"""


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str]]:
    code = main(list(argv))
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, err


def test_resume_with_another_reference_is_refused_unless_restarted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    first = run_sweep(load_spec(SPEC), out, serial=True, progress=False)
    assert len(first) == 1 and first.loc[0, "outcome"] == "completed"
    other = SPEC.replace("y = 0.3", "y = 0.5")
    assert load_spec(other).key != load_spec(SPEC).key
    spec_file = tmp_path / "other.toml"
    spec_file.write_text(other)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(out), "--serial", "--no-progress")
    assert code == 2 and len(err) == 1, err
    assert "the spec changed: reference" in err[0] and "0.3" in err[0] and "0.5" in err[0] and "--restart" in err[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing written, spec.toml kept
    with pytest.raises(SpecError, match="reference"):
        run_sweep(load_spec(other), out, serial=True, progress=False)
    # the row id holds the reference: the new spec's row is not the old one
    code, err = _cli(capsys, "sweep", str(spec_file), "--out", str(out), "--serial", "--no-progress", "--restart")
    assert code == 0, err
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == 1 and table.loc[0, "row_id"] != first.loc[0, "row_id"]
    assert (out / "spec.toml").read_text() == other
    assert table.loc[0, "y_error_rms"] != pytest.approx(first.loc[0, "y_error_rms"])


def test_growing_the_spec_is_still_a_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    run_sweep(load_spec(SPEC), out, serial=True, progress=False)
    grown = run_sweep(load_spec(SPEC.replace('["dfff"]', '["dfff", "lqr"]')), out, serial=True, progress=False)
    assert grown.attrs["timing"]["n_run"] == 1 and len(grown) == 2
    monkeypatch.setattr(sweep_runner, "run_row", lambda *a: pytest.fail("ran a row again"))
    again = run_sweep(load_spec(SPEC.replace('["dfff"]', '["dfff", "lqr"]')), out, serial=True, progress=False)
    assert again.attrs["timing"]["n_run"] == 0

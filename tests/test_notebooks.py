"""The worked-example notebooks: stripped in the repository, executable top to bottom, and the
new-system notebook's model file usable from the command line.

The execution test runs each notebook in a fresh ``python3`` kernel with nbclient (cwd =
``notebooks/``), fails on the first cell error, and checks the three together stay within the
5-minute budget; it takes about a minute, hence ``slow``.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

from flatmpc.cli import main  # noqa: E402

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = ("01_quarter_car.ipynb", "02_new_flat_system.ipynb", "03_tuning.ipynb", "04_tracking.ipynb",
             "05_robustness.ipynb", "06_estimation.ipynb", "07_planning.ipynb",
             "08_half_car.ipynb")
NEW_MODEL = NB_DIR / "models" / "motor_flexible_shaft.py"
CELL_TIMEOUT_S = 240
TOTAL_BUDGET_S = 300.0


def _has_outputs(nb: nbformat.NotebookNode) -> list[int]:
    return [i for i, c in enumerate(nb.cells)
            if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_is_committed_without_outputs(name: str) -> None:
    nb = nbformat.read(NB_DIR / name, as_version=4)
    dirty = _has_outputs(nb)
    assert not dirty, f"{name}: code cells {dirty} hold outputs; run `python notebooks/strip_outputs.py`."
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"


def test_new_model_is_not_bundled() -> None:
    from flatmpc.model_loader import bundled_models

    assert NEW_MODEL.is_file()
    assert NEW_MODEL.stem not in bundled_models()


def test_cli_derive_new_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["derive", str(NEW_MODEL)]) == 0
    out = capsys.readouterr().out
    assert "relative degree 4" in out
    assert "PASSED" in out


def test_cli_compare_new_model(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["compare", "--model", str(NEW_MODEL), "--duration", "0.1",
               "--controllers", "mpc-df,nmpc-ipopt,dfff"])
    out = capsys.readouterr().out
    assert rc == 0, out
    for name in ("mpc-df", "nmpc-ipopt", "dfff"):
        assert name in out


@pytest.mark.slow
def test_notebooks_execute_within_budget() -> None:
    from nbclient import NotebookClient

    seconds = {}
    for name in NOTEBOOKS:
        nb = nbformat.read(NB_DIR / name, as_version=4)
        client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                resources={"metadata": {"path": str(NB_DIR)}})
        t0 = time.perf_counter()
        client.execute()  # raises CellExecutionError (with the cell and traceback) on any error
        seconds[name] = time.perf_counter() - t0
    total = sum(seconds.values())
    assert total < TOTAL_BUDGET_S, f"notebooks took {total:.0f} s > {TOTAL_BUDGET_S:.0f} s: {seconds}"

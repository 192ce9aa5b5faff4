"""Fault injection, long setups: a QP whose setup cannot finish within the cap is refused before the
backend starts (one line, with the estimate), and a long one is announced once with its estimate.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc import notes
from flatmpc.cli import main
from flatmpc.errors import ConfigurationError
from flatmpc.qp import QPProblem, make_qp_solver, setup_cost


@pytest.fixture()
def model(tmp_path: Path) -> Path:
    return write_model(tmp_path, MODEL_SRC_NO_D)


@pytest.fixture(autouse=True)
def fresh_notes() -> None:
    notes.forget()


def _lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.strip()]


def test_bench_with_a_setup_over_the_cap_is_refused_up_front(
    model: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(setup_cost.ENV_MAX_SETUP_S, "0.001")
    t0 = time.perf_counter()
    code = main(["bench", "--model", str(model), "--controllers", "mpc-df@Np=400", "--steps", "20", "--repeat", "1",
                 "--warmup", "0"])
    err = _lines(capsys.readouterr().err)
    assert time.perf_counter() - t0 < 20
    assert code == 2 and len(err) == 1, err  # the case's Np is refused before any run: a usage error
    assert "setting up the QP" in err[0] and "400 variables" in err[0] and "over the cap of 0.001 s" in err[0]
    assert "FLATMPC_MAX_SETUP_S" in err[0]


def test_a_long_setup_is_announced_once_with_its_estimate(capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(setup_cost, "NOTE_SECONDS", 0.0)
    n = 60
    problem = QPProblem(np.eye(n), np.ones(n), -np.ones(n), np.ones(n), np.ones((3, n)), -np.ones(3), np.ones(3))
    for _ in range(2):
        make_qp_solver("daqp", problem)
    err = _lines(capsys.readouterr().err)
    assert err == [f"note: setting up the QP ({n} variables, 3 rows, daqp) takes about "
                   f"{setup_cost.setup_estimate(n, 3, 'daqp')[0]:.3g} s"]


def test_a_setup_that_would_not_fit_in_memory_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigurationError, match=r"would need about .* nothing was allocated"):
        setup_cost.check_qp_setup(10**6, 10**6, "daqp")
    with pytest.raises(ConfigurationError, match="FLATMPC_MAX_SETUP_S"):
        monkeypatch.setenv(setup_cost.ENV_MAX_SETUP_S, "soon")
        setup_cost.max_setup_seconds()


def test_the_estimate_follows_the_measured_rates() -> None:
    seconds, nbytes = setup_cost.setup_estimate(2400, 4800, "daqp")
    assert 20 < seconds < 100 and nbytes == 8 * (2400**2 + 2 * 4800 * 2400)
    assert setup_cost.setup_estimate(4000, 6000, "daqp")[0] > setup_cost.DEFAULT_MAX_SETUP_S  # Np = 2000, soft rows

"""Fault injection, Ctrl-C wrapped by a library: CasADi re-raises a KeyboardInterrupt from inside its
calls as a RuntimeError carrying its text (and the interrupt as its context), and a caller may wrap
that again in a FlatMPCError. No broad handler may take it for a failed solve, build or run: the
interrupt reaches the top, and the command exits 130 with one line.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import pytest
from faults_model import MODEL_SRC_NO_D, write_model

from flatmpc.cli import main
from flatmpc.compiled import codegen
from flatmpc.compiled.fast import FastFunction
from flatmpc.errors import SolverError, is_interrupt
from flatmpc.experiment import Experiment
from flatmpc.qp.base import QPSolver
from flatmpc.qp.problem import QPResult


def casadi_wrapped_interrupt() -> RuntimeError:
    """A RuntimeError as CasADi raises it when Ctrl-C arrives inside a Function call."""
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError(".../casadi/core/function_internal.hpp:1290: Error in Function::call for 'qp' "
                               "[SXFunction] at .../casadi/core/function.cpp:1432: KeyboardInterrupt") from None
    except RuntimeError as e:
        e.__context__ = KeyboardInterrupt()
        return e


class InterruptedBackend(QPSolver):
    """A real adapter whose third solve is interrupted inside the backend."""

    def __init__(self, inner: QPSolver) -> None:
        super().__init__(inner.current_problem(), inner.settings)
        self.inner, self.calls = inner, 0
        self.accepts_x0 = inner.accepts_x0  # type: ignore[misc]

    @property
    def name(self) -> str:
        return self.inner.name

    def reset_warm_start(self) -> None:
        self.inner.reset_warm_start()

    def solve(self, g: object = None, **kw: object) -> QPResult:
        self.calls += 1
        if self.calls == 3:
            raise casadi_wrapped_interrupt()
        return self.inner.solve(g, **kw)


@pytest.fixture(scope="module")
def exp(tmp_path_factory: pytest.TempPathFactory) -> Experiment:
    return Experiment.from_model(write_model(tmp_path_factory.mktemp("model"), MODEL_SRC_NO_D), duration=0.1)


def test_the_qp_wrapper_passes_an_interrupt_on(exp: Experiment) -> None:
    ctrl = exp.make_controller("mpc-df", solver="daqp", unconstrained_fast_path=False)
    ctrl.qp = InterruptedBackend(ctrl.qp)
    with pytest.raises(KeyboardInterrupt):  # not the logged fallback of a failed solve
        exp.run(ctrl)


def test_the_compiled_code_fallback_passes_an_interrupt_on(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FLATMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("FLATMPC_FAST_MODE", raising=False)
    if codegen.find_compiler()[0] is None:
        pytest.skip("no C compiler: the generator is never called")

    def interrupted(*args: object, **kwargs: object) -> str:
        raise casadi_wrapped_interrupt()

    monkeypatch.setattr(codegen, "generate_source", interrupted)
    x = ca.SX.sym("x")
    with pytest.raises(KeyboardInterrupt):  # not a fallback to the buffer mode
        FastFunction(ca.Function("interrupted_fn", [x], [ca.sin(x) * x], ["x"], ["y"]), mode="auto")


def test_reproduce_interrupted_in_a_diagnostic_run_exits_130(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real = Experiment.run
    calls = []

    def run(self: Experiment, *args: object, **kwargs: object) -> object:
        calls.append(1)
        if len(calls) == 3:  # after both main runs: a failure there would only be a finding of the report
            try:
                raise casadi_wrapped_interrupt()
            except RuntimeError as e:
                raise SolverError(f"the solver failed: {e}") from e
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Experiment, "run", run)
    out = tmp_path / "rep"
    code = main(["reproduce", "--duration", "0.05", "--out", str(out)])
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 130 and len(lines) == 1 and "interrupted" in lines[0], err
    assert not (out / "report.md").exists()


def test_what_counts_as_an_interrupt() -> None:
    assert is_interrupt(casadi_wrapped_interrupt())
    assert is_interrupt(SolverError("wrapped").with_traceback(None)) is False
    try:
        try:
            raise casadi_wrapped_interrupt()
        except RuntimeError as e:
            raise SolverError("the solver failed") from e
    except SolverError as outer:
        assert is_interrupt(outer)
    assert not is_interrupt(RuntimeError("Error in Function::call for 'f': nan detected"))

"""Fault injection, run layer: QP backends that raise, return nan or time out; a road that turns nan
mid-run; result files on a full, read-only or damaged disk; an interrupted reproduction.

Every case checks the fault contract: a FlatMPCError (or the controller's logged
fallback), no non-finite value in the plant or in any file, no partial file left.
"""

from __future__ import annotations

import errno
import json
import os
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from faults_model import MODEL_SRC, MODEL_SRC_NO_D, write_model

from flatmpc.controllers.base import StepStatus
from flatmpc.errors import FileError, FlatMPCError, MissingFileError
from flatmpc.experiment import Experiment
from flatmpc.qp import QPProblem, QPResult, QPStatus, make_qp_solver
from flatmpc.qp.base import QPSolver
from flatmpc.simulation import SimulationResult
from flatmpc.simulation import files as result_files


@pytest.fixture(scope="module")
def exp_no_d(tmp_path_factory: pytest.TempPathFactory) -> Experiment:
    return Experiment.from_model(write_model(tmp_path_factory.mktemp("model"), MODEL_SRC_NO_D))


@pytest.fixture(scope="module")
def exp_d(tmp_path_factory: pytest.TempPathFactory) -> Experiment:
    return Experiment.from_model(write_model(tmp_path_factory.mktemp("model_d"), MODEL_SRC))


@pytest.fixture(scope="module")
def result(exp_no_d: Experiment) -> SimulationResult:
    return exp_no_d.run("mpc-df")


def _all_finite(r: SimulationResult) -> bool:
    arrays = [r.t, r.x, r.u, r.d, r.q, r.step_time] + ([r.v] if r.v is not None else [])
    return all(np.isfinite(a).all() for a in arrays)


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".partial_")]


# ------------------------------------------------------------------------------------------ QP faults


class Faulty(QPSolver):
    """A real adapter that, from solve number ``start`` on, raises, times out or returns garbage."""

    def __init__(self, inner: QPSolver, fault: str, start: int) -> None:
        super().__init__(inner.current_problem(), inner.settings)
        self.inner, self.fault, self.start, self.calls = inner, fault, start, 0
        self.accepts_x0 = inner.accepts_x0  # type: ignore[misc]

    @property
    def name(self) -> str:
        return self.inner.name

    def reset_warm_start(self) -> None:
        self.calls = 0
        self.inner.reset_warm_start()

    def solve(self, g: np.ndarray | None = None, **kw: np.ndarray | None) -> QPResult:
        self.calls += 1
        if self.calls < self.start:
            return self.inner.solve(g, **kw)
        if self.fault == "raise":
            raise RuntimeError("injected crash inside the backend")
        if self.fault == "timeout":
            raise TimeoutError("injected: the backend exceeded its time budget")
        res = self.inner.solve(g, **kw)
        if self.fault == "nan_solved":
            res.x = np.full_like(res.x, np.nan)
        elif self.fault == "inf_objective":
            res.objective = float("inf")
        elif self.fault == "max_iter":
            res.status, res.backend_status = QPStatus.MAX_ITER, "MAX_ITER (injected)"
        assert res.status in (QPStatus.SOLVED, QPStatus.MAX_ITER)
        return res


EXPECTED_WHY = {
    "raise": "exception: RuntimeError: injected crash",
    "timeout": "exception: TimeoutError",
    "nan_solved": "non-finite solution",
    "inf_objective": "non-finite solution",
    "max_iter": "MAX_ITER",
}


@pytest.mark.parametrize("solver", ["proxsuite", "daqp", "osqp"])
@pytest.mark.parametrize("fault", list(EXPECTED_WHY))
def test_qp_fault_gives_the_logged_fallback(exp_no_d: Experiment, solver: str, fault: str, tmp_path: Path) -> None:
    ctrl = exp_no_d.make_controller("mpc-df", solver=solver, unconstrained_fast_path=False)
    ctrl.qp = Faulty(ctrl.qp, fault, start=10)
    r = exp_no_d.run(ctrl)
    assert r.n_steps == 50 and _all_finite(r)  # nothing non-finite reached the plant
    status = r.status.tolist()
    assert all(s == StepStatus.OK for s in status[:9])
    assert all(s == StepStatus.FALLBACK for s in status[9:])
    falls = [e for e in r.events if e.kind == "fallback"]
    assert len(falls) == 41 and EXPECTED_WHY[fault] in falls[0].message
    vmin, vmax = exp_no_d.scenario.v_bounds_array(1)
    assert np.all(r.v >= vmin[0] - 1e-9) and np.all(r.v <= vmax[0] + 1e-9)  # the shifted plan stays in the box
    back = SimulationResult.load(r.save(tmp_path / "r.npz"))
    np.testing.assert_array_equal(back.u, r.u)


def _box_qp() -> QPProblem:
    rng = np.random.default_rng(7)
    M = rng.normal(size=(4, 4))
    return QPProblem(M @ M.T + 4 * np.eye(4), rng.normal(size=4) * 10, -np.ones(4), np.ones(4))


class _Raising:
    def __getattr__(self, name: str) -> object:
        def fail(*args: object, **kwargs: object) -> None:
            raise ValueError(f"injected failure in backend call {name}")

        return fail


@pytest.mark.parametrize("solver, attr", [("proxsuite", "_qp"), ("daqp", "_d"), ("osqp", "_qpsolvers")])
def test_real_adapters_turn_backend_exceptions_into_failed_results(solver: str, attr: str) -> None:
    qp = make_qp_solver(solver, _box_qp())
    assert qp.solve(np.ones(4)).ok
    setattr(qp, attr, _Raising())
    res = qp.solve(np.ones(4))
    assert res.status == QPStatus.FAILED and not res.ok
    assert "exception: ValueError: injected failure" in res.backend_status
    assert np.isnan(res.x).all() and res.x.shape == (4,)


def test_caller_mistakes_still_raise() -> None:
    qp = make_qp_solver("daqp", _box_qp())
    with pytest.raises(FlatMPCError):
        qp.solve(np.ones(5))  # wrong shape: a DimensionError, not a silent fallback


# ------------------------------------------------------------------------------------------ road faults


class NanRoad:
    """A one-channel road that returns nan from t = 0.2 s on (a broken data source)."""

    name = "nan_after_0.2s"
    nd = 1
    max_order = 4

    def evaluate(self, t: np.ndarray, order: int = 2) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.zeros((t.size, order + 1, 1))
        out[:, 0, 0] = 0.05 * np.sin(3 * t)
        out[t > 0.2] = np.nan
        return out


@pytest.mark.parametrize("controller", ["passive", "dfff", "lqr"])
def test_road_returning_nan_mid_run_is_refused(exp_d: Experiment, controller: str) -> None:
    exp = replace(exp_d, disturbance=NanRoad())
    with pytest.raises(FlatMPCError) as info:
        exp.run(controller)
    res = getattr(info.value, "result", None)
    assert res is None or _all_finite(res)
    assert "non-finite" in str(info.value)


# ------------------------------------------------------------------------------------------ files


def test_non_finite_data_are_never_written(result: SimulationResult, tmp_path: Path) -> None:
    x = result.x.copy()
    x[7, 1] = np.nan
    bad = replace(result, x=x)
    for suffix in (".npz", ".csv"):
        with pytest.raises(FileError, match=r"field x holds a non-finite value .* index \(7, 1\)"):
            bad.save(tmp_path / f"bad{suffix}")
    assert list(tmp_path.iterdir()) == []


def test_csv_has_no_nan_text_and_round_trips(result: SimulationResult, tmp_path: Path) -> None:
    r = replace(result, metadata={**result.metadata, "score": float("nan"), "limit": float("inf")})
    path = r.save(tmp_path / "r.csv")
    text = path.read_text()
    assert "nan" not in text.lower() and "inf" not in text.lower()
    side = json.loads(path.with_suffix(".json").read_text())  # strict JSON: no NaN tokens
    assert side["metadata"]["score"] is None and side["metadata"]["limit"] is None
    back = SimulationResult.load(path)
    np.testing.assert_array_equal(back.x, r.x)
    np.testing.assert_array_equal(back.u, r.u)
    np.testing.assert_array_equal(back.status, r.status)


def test_zero_step_result_saves_both_files(result: SimulationResult, tmp_path: Path) -> None:
    empty = result.truncated(0)
    for suffix in (".npz", ".csv"):
        back = SimulationResult.load(empty.save(tmp_path / f"e{suffix}"))
        assert back.n_steps == 0 and np.array_equal(back.x, empty.x)


@pytest.mark.parametrize("where", ["npz_write", "fsync", "replace"])
@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_full_or_read_only_disk_keeps_the_old_file(
    result: SimulationResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str, err: int
) -> None:
    target = tmp_path / "r.npz"
    result.save(target)
    old = target.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError(err, os.strerror(err))

    if where == "npz_write":
        monkeypatch.setattr(np, "savez", boom)
    elif where == "fsync":
        monkeypatch.setattr(result_files.os, "fsync", boom)
    else:
        monkeypatch.setattr(result_files.os, "replace", boom)
    with pytest.raises(FileError, match=os.strerror(err)) as info:
        replace(result, controller_name="new").save(target)
    assert isinstance(info.value, OSError)
    assert "Free disk space" in str(info.value) or "write access" in str(info.value)
    monkeypatch.undo()
    assert target.read_bytes() == old  # the old file, intact
    assert _leftovers(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]


def test_interrupt_while_writing_leaves_no_partial_file(
    result: SimulationResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        result.save(tmp_path / "r.npz")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused_before_writing(result: SimulationResult, tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(FileError, match="not writable"):
            result_files.check_output_dir(ro)
        with pytest.raises(FileError):
            result.save(ro / "r.npz")
    finally:
        ro.chmod(0o755)


def test_output_targets_checked(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileError, match="is not a folder"):
        result_files.check_output_dir(tmp_path / "file")
    with pytest.raises(FileError, match="is a file, not a folder"):
        result_files.check_output_dir(tmp_path / "file" / "sub")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(FileError, match="is a folder"):
        result_files.check_output_file(tmp_path / "dir.csv")
    assert result_files.check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "not_a_result"])
def test_damaged_npz_is_a_flatmpc_error(result: SimulationResult, tmp_path: Path, damage: str) -> None:
    path = result.save(tmp_path / "r.npz")
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"PK\x03\x04 not really a zip" * 10)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("x.npy", b"\x93NUMPY junk")
    with pytest.raises(FlatMPCError):
        SimulationResult.load(path)


def test_damaged_or_missing_csv_and_npz(result: SimulationResult, tmp_path: Path) -> None:
    with pytest.raises(MissingFileError):
        SimulationResult.load(tmp_path / "missing.npz")
    path = result.save(tmp_path / "r.csv")
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[: len(lines) // 2]) + "\n" + lines[len(lines) // 2][:5] + "\n")
    with pytest.raises(FileError):
        SimulationResult.load(path)


# ------------------------------------------------------------------------------------------ reproduce


@pytest.mark.slow  # over 5 s: the default run stays within its 3 minutes
def test_interrupted_reproduction_keeps_the_old_one(tmp_path: Path) -> None:
    from flatmpc.reproduce import DEFAULT_RUNS, reproduce

    out = tmp_path / "rep"
    (out / "runs").mkdir(parents=True)
    old = {
        "report.md": "old report\n",
        "results.json": json.dumps({"format": "flatmpc.reproduce", "figures": ["fig_old.png"],
                                    "runs": {"gone": {"files": ["runs/gone.npz"]}}}),
        "fig_old.png": "old figure",
        "runs/gone.npz": "old log",
        "notes.txt": "the user's own file",
    }
    for name, text in old.items():
        (out / name).write_text(text)
    mains = [s for s in DEFAULT_RUNS if s.main]

    def interrupt_when_writing(line: str) -> None:
        if line.startswith("wrote") and "figures" in line:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        reproduce(out, duration=0.05, runs=mains, progress=interrupt_when_writing)
    for name, text in old.items():  # every old file as it was, nothing new beside it
        assert (out / name).read_text() == text
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == sorted([*old, "runs"])

    res = reproduce(out, duration=0.05, runs=mains)
    assert res.ok and res.out_dir == out
    assert (out / "notes.txt").read_text() == old["notes.txt"]  # not ours: kept
    for name in ("fig_old.png", "runs/gone.npz", "INCOMPLETE"):  # the previous reproduction's: gone
        assert not (out / name).exists()
    assert (out / "report.md").read_text() != old["report.md"]
    assert all(p.is_file() and p.is_relative_to(out) for p in res.files)
    results = json.loads((out / "results.json").read_text())  # strict JSON
    assert results["complete"] is True
    assert _leftovers(out) == []

"""Running a sweep: validation, the Dask cluster, resumable results, progress.

Call contract
-------------
``run_sweep(spec, out, *, workers=2, scheduler=None, client=None, serial=False, progress=True,
restart=False) -> pandas.DataFrame``:

1. ``validate(spec)`` loads the model and checks every name (controllers, plant parameters,
   noise signals, scenario fields, road options, the ``[reference]``'s flat outputs) and builds
   each controller once with the first value of each of its axes, so an unknown option fails
   here (and the compiled code lands in the on-disk cache the workers load from). Errors raise
   :class:`SpecError` (or the registry's UnknownOptionError) before anything is written.
2. A folder holding results of a spec whose experiment differs (any of
   :data:`~flatmpc.sweep.sampling.EXPERIMENT_FIELDS`, compared with its ``spec.toml``) is
   refused with a SpecError naming each changed field, before anything is written, unless
   ``restart=True``, which removes those results first (adding controllers, axis values or
   samples is a resume, not a change). The rows (:func:`~flatmpc.sweep.sampling.expand`)
   already in ``out`` (``results.parquet`` and ``parts/*.parquet``) are skipped; the rest are
   submitted one task per row with the row id as the Dask key, to ``client``, or a
   ``distributed.Client(scheduler)``, or a new
   ``LocalCluster(n_workers=workers, threads_per_worker=1, processes=True)``; ``serial=True``
   runs them in this process instead. A scheduler that cannot be reached, or does not answer
   Dask's handshake within :data:`CONNECT_TIMEOUT` (a port that accepts and stays silent),
   raises SpecError before anything is written. Tasks lost with a worker are recomputed by the scheduler.
3. Completed records are appended to ``out/parts/`` (a Parquet file at most every
   ``FLUSH_SECONDS`` or ``FLUSH_ROWS``), so an interrupted sweep keeps what it finished. At
   the end the parts are merged into ``out/results.parquet`` and ``out/results.csv`` (one row
   per run of the spec, in expansion order, duplicates by id dropped) and removed; the spec is
   kept as ``out/spec.toml``. No file holds NaN or inf: a missing value is an empty CSV cell and
   a Parquet null, and a metric that applies to no row (W_k comfort without a suspension) is no
   column.

A tqdm progress bar (runs done, rate, ETA) goes to stderr unless ``progress=False``. The
returned table's ``attrs["timing"]`` holds the wall times [s] of validation, connection (cluster
start), the runs (first submission to last record) and the total, and ``n_run``, the rows run now.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from flatmpc.errors import FlatMPCError
from flatmpc.sweep.sampling import Row, changed_fields, expand
from flatmpc.sweep.spec import SpecError, SweepSpec, load_spec
from flatmpc.sweep.task import APPLICABLE_METRICS, build_controller, run_row

__all__ = ["CONNECT_TIMEOUT", "FLUSH_ROWS", "FLUSH_SECONDS", "check_resume", "load_results", "run_sweep", "validate"]

FLUSH_ROWS = 200
FLUSH_SECONDS = 10.0
CONNECT_TIMEOUT = "10s"
"""How long to try to reach a ``--scheduler`` before giving up."""
RESULTS = "results.parquet"


def validate(spec: SweepSpec) -> list[Row]:
    """Check ``spec`` against its model (module docstring) and return its rows."""
    from flatmpc.controllers.registry import controller_names
    from flatmpc.experiment import Experiment
    from flatmpc.uncertainty import Dispersion, check_parameter_names

    exp = Experiment.from_model(spec.model, scenario=spec.scenario)  # unknown model or scenario: UnknownOptionError
    for c in spec.controllers:
        if c not in controller_names():
            from flatmpc.errors import UnknownOptionError

            raise UnknownOptionError("controller", c, controller_names())
    check_parameter_names(exp.system, list(spec.plant))
    check_parameter_names(exp.system, [a.key.split(".", 1)[1] for a in (*spec.grid, *spec.ranges)
                                       if a.prefix == "plant"])
    params = {par.name: par for par in exp.system.parameters}
    p_nominal = dict(zip(exp.system.parameter_names, (float(v) for v in exp.system.p_default), strict=True))
    for k, v in spec.plant.items():  # every plant value the sweep can give, finite and physical, up front
        if not isinstance(v, Dispersion):
            params[k].check(v, "plant:")
        elif p_nominal[k] == 0.0:  # a factor of 0 is 0: the dispersion would change nothing
            raise SpecError(
                f"plant.{k}: a dispersion is a factor of the nominal value, and {k}'s nominal value is 0, so every run "
                f"would have {k} = 0. Give absolute values instead: a grid axis, e.g. \"plant.{k}\" = [0.1, 0.2] "
                f"under [grid], or (random or lhs sampling) a range \"plant.{k}\" = [lo, hi] under [ranges]."
            )
    for a in spec.grid:
        if a.prefix == "plant":
            for v in a.values:
                params[a.key.split(".", 1)[1]].check(v, f"grid.{a.key}:")
    for r in spec.ranges:
        if r.prefix == "plant":
            for v in (r.lo, r.hi):
                params[r.key.split(".", 1)[1]].check(v, f"ranges.{r.key}:")
    road_axes = [a.key for a in (*spec.grid, *spec.ranges) if a.prefix == "road"]
    if any(k.startswith("road.") for k in road_axes) and spec.road is None and "road" not in road_axes:
        from flatmpc.sweep.task import named_road

        named_road(exp.scenario.road, exp.model.name)  # options of the scenario's own road: it must be a named one
    if spec.noise is not None:
        spec.noise.check_names(exp.system.state_names, exp.system.disturbance_names, exp.maps.n_dbar_orders)
    if spec.reference is not None:  # every flat output named, and only those
        if exp.maps is None:
            raise SpecError(f"reference: the model {exp.system.name!r} has no flatness maps, so it cannot track a "
                            "setpoint of its flat outputs; remove [reference].")
        try:
            spec.reference.bind(exp.maps)
        except FlatMPCError as e:
            raise SpecError(f"reference: {' '.join(str(e).split())}") from None
    rows = expand(spec)
    if not rows:
        raise SpecError("the spec expands to no runs; give at least one controller and one value per axis.")
    seen: set[str] = set()
    for r in rows:  # the first row of each controller: every option name, road and scenario key
        if r.controller in seen:
            continue
        seen.add(r.controller)
        exp_r, _ = build_controller(spec, r)
        if exp_r.scenario.measurement is not None:
            exp_r.scenario.measurement.check_names(exp_r.system.state_names, exp_r.system.disturbance_names,
                                                   exp_r.maps.n_dbar_orders)
        exp_r.realize(r.seed, dict(r.quantiles) or None)
    return rows


def load_results(out: str | Path) -> Any:
    """The records already in ``out`` (results.parquet and parts), as one DataFrame (maybe empty)."""
    import pandas as pd

    out = Path(out)
    frames = []
    if (out / RESULTS).is_file():
        frames.append(pd.read_parquet(out / RESULTS))
    parts = sorted((out / "parts").glob("*.parquet")) if (out / "parts").is_dir() else []
    frames += [pd.read_parquet(p) for p in parts]
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True)
    return df.drop_duplicates("row_id", keep="first").reset_index(drop=True)


def _result_files(out: Path) -> list[Path]:
    """The result files of a sweep in ``out`` (the merged tables and the parts)."""
    files = [out / n for n in (RESULTS, "results.csv") if (out / n).is_file()]
    if (out / "parts").is_dir():
        files += sorted((out / "parts").glob("*.parquet"))
    return files


def check_resume(spec: SweepSpec, out: str | Path, restart: bool = False) -> None:
    """Refuse to resume into ``out`` when its results come from a spec with another experiment.

    Compares ``spec`` with ``out/spec.toml`` on :data:`~flatmpc.sweep.sampling.EXPERIMENT_FIELDS`.
    With ``restart=True`` the old results (and spec) are removed instead. Nothing is written or
    removed when the spec is refused.
    """
    out = Path(out)
    files = _result_files(out)
    if not files:
        return
    saved = out / "spec.toml"
    what = ""
    if saved.is_file():
        try:
            old = load_spec(saved)
        except SpecError as e:
            what = f"its spec.toml is not a valid spec ({' '.join(str(e).split())})"
        else:
            diff = changed_fields(old, spec)
            if diff:
                what = "the spec changed: " + "; ".join(f"{k} {a} -> {b}" for k, a, b in diff)
    elif spec.source:
        what = "it holds results without their spec.toml"
    if not what:
        return
    if not restart:
        raise SpecError(
            f"{out} holds {len(files)} result file(s) of another sweep: {what}. Resuming would mix runs of two "
            "specs; give another --out, or --restart to remove those results and start over."
        )
    for f in [*files, saved]:
        f.unlink(missing_ok=True)
    if (out / "parts").is_dir() and not any((out / "parts").iterdir()):
        (out / "parts").rmdir()


def _write_atomic(df: Any, path: Path, kind: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    if kind == "parquet":
        df.to_parquet(tmp, index=False)
    else:
        df.to_csv(tmp, index=False, float_format="%.17g", na_rep="")  # records hold None, not NaN (task.py)
    os.replace(tmp, path)


class _Sink:
    """Buffers records and appends them to ``out/parts`` as Parquet files."""

    def __init__(self, out: Path) -> None:
        self.dir = out / "parts"
        self.buffer: list[dict[str, Any]] = []
        self.last = time.monotonic()
        self.count = 0

    def add(self, rec: dict[str, Any]) -> None:
        self.buffer.append(rec)
        if len(self.buffer) >= FLUSH_ROWS or time.monotonic() - self.last > FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        import pandas as pd

        self.last = time.monotonic()
        if not self.buffer:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        self.count += 1
        _write_atomic(pd.DataFrame(self.buffer), self.dir / f"part-{time.time_ns()}-{self.count:05d}.parquet",
                      "parquet")
        self.buffer = []


def _seconds(text: str) -> float:
    from dask.utils import parse_timedelta

    return float(parse_timedelta(text, default="seconds"))


def _probe_scheduler(address: str, timeout: float) -> None:
    """Open a comm to ``address`` and ask its identity; TimeoutError unless it answers within ``timeout`` [s].

    Dask's own ``connect`` bounds the TCP connection but not the handshake read after it, so a
    port that accepts and never answers would hang the Client; this probe bounds both. It runs
    its event loop in a thread of its own (the caller may be inside a running loop).
    """
    import asyncio
    import threading

    async def identity() -> object:
        from distributed.comm import connect

        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    outcome: dict[str, BaseException | object] = {}

    def main() -> None:
        try:
            outcome["reply"] = asyncio.run(asyncio.wait_for(identity(), timeout))
        except BaseException as e:  # reported by the caller
            outcome["error"] = e

    thread = threading.Thread(target=main, name="flatmpc-scheduler-probe", daemon=True)
    thread.start()
    thread.join(timeout + 2.0)
    err = outcome.get("error")
    if thread.is_alive() or isinstance(err, TimeoutError):
        raise TimeoutError(f"no answer within {timeout:g} s: the port accepts no connection, or accepts and no Dask "
                           "scheduler replies there")
    if err is not None:
        raise err


def _connect(scheduler: str | None, workers: int) -> tuple[Any, Any]:
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            _probe_scheduler(scheduler, _seconds(CONNECT_TIMEOUT))
            return Client(scheduler, timeout=CONNECT_TIMEOUT), None
        except (OSError, TimeoutError, ValueError) as e:
            raise SpecError(
                f"cannot reach the Dask scheduler at {scheduler!r} ({type(e).__name__}: {' '.join(str(e).split())}); "
                "start it (`dask scheduler`) or check the address (tcp://host:8786)."
            ) from None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SpecError(f"--workers: expected an integer >= 1, received {workers!r}.")
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0")
    return Client(cluster), cluster


def _results(futures: Iterable[Any], client: Any) -> Iterable[dict[str, Any]]:
    from distributed import as_completed

    for fut in as_completed(futures):
        yield fut.result()
        fut.release()


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    workers: int = 2,
    scheduler: str | None = None,
    client: Any = None,
    serial: bool = False,
    progress: bool = True,
    restart: bool = False,
) -> Any:
    """Run every missing row of ``spec`` into ``out`` and return the results table (module docstring)."""
    import pandas as pd

    out = Path(out)
    t_start = time.perf_counter()
    from flatmpc.simulation.files import check_output_dir

    check_output_dir(out, "sweep results folder")
    rows = validate(spec)
    check_resume(spec, out, restart)
    t_valid = time.perf_counter()
    done = load_results(out)
    done_ids = set(done["row_id"]) if len(done) else set()
    missing = [r for r in rows if r.row_id not in done_ids]
    own = None
    if missing and not serial and client is None:
        client, own = _connect(scheduler, workers)
    t_conn = time.perf_counter()
    t_runs = t_conn
    try:
        out.mkdir(parents=True, exist_ok=True)
        if spec.source:
            (out / "spec.toml").write_text(spec.source, encoding="utf-8")
        sink = _Sink(out)
        if missing:
            from tqdm import tqdm

            if serial:
                records: Iterable[dict[str, Any]] = (run_row(spec, r) for r in missing)
            else:
                futures = client.map(run_row, [spec] * len(missing), missing,
                                     key=[f"flatmpc-sweep-{r.row_id}" for r in missing], pure=False)
                records = _results(futures, client)
            bar = tqdm(total=len(missing), unit="run", desc="flatmpc sweep", file=sys.stderr, disable=not progress,
                       dynamic_ncols=True)
            try:
                for rec in records:
                    sink.add(rec)
                    bar.update(1)
            finally:
                bar.close()
                sink.flush()
                t_runs = time.perf_counter()
    finally:
        if own is not None:
            client.close()
            own.close()
    table = load_results(out)
    order = {r.row_id: i for i, r in enumerate(rows)}
    table = table[table["row_id"].isin(order)].copy()
    table["_order"] = table["row_id"].map(order)
    table = table.sort_values("_order").drop(columns="_order").reset_index(drop=True)
    # a metric that applies to no row (the W_k comfort of a non-suspension model) is no column
    table = table.drop(columns=[c for c in APPLICABLE_METRICS if c in table and table[c].isna().all()])
    _write_atomic(table, out / RESULTS, "parquet")
    _write_atomic(table, out / "results.csv", "csv")
    for p in (out / "parts").glob("*.parquet") if (out / "parts").is_dir() else []:
        p.unlink()
    if (out / "parts").is_dir() and not any((out / "parts").iterdir()):
        (out / "parts").rmdir()
    result = pd.DataFrame(table)
    result.attrs["timing"] = {"validate_s": t_valid - t_start, "connect_s": t_conn - t_valid,
                              "runs_s": t_runs - t_conn, "total_s": time.perf_counter() - t_start,
                              "n_run": len(missing)}
    return result

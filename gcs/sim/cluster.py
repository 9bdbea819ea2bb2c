"""Batch scenarios beyond one machine: the same chunks on a Dask distributed cluster, and resumable output.

``gcs sweep --batch N --scheduler tcp://HOST:PORT`` hands the scenario list of
:func:`gcs.sim.batch.random_scenarios` to a running Dask scheduler
(``pip install '.[cluster]'``; ``dask scheduler`` and ``dask worker`` processes
with this project installed): every worker runs whole chunks on the compiled
engine (:func:`gcs.sim.batch._run_chunk`, the function the local process pool
runs), so the per-scenario rows are the same numbers as a local run of the
same seed (only ``sim_wall_s`` differs).

Rows are appended to ``batch-progress.csv`` as chunks finish, next to
``batch-plan.json`` (the sweep's parameters); ``--resume`` reads both, refuses
a different plan, and runs only the scenarios not yet there.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gcs.config import ConfigError
from gcs.sim.batch import BATCH_FIELDS, _run_chunk
from gcs.sim.offline import SimulationConfig

#: Scenarios per task sent to a worker.
CHUNK = 8
PROGRESS_FILE = "batch-progress.csv"
PLAN_FILE = "batch-plan.json"


def simulate_on_cluster(configs: Sequence[tuple[int, SimulationConfig]], scheduler: str,
                        on_rows: Callable[[list[dict[str, Any]]], None], timeout_s: float = 30.0) -> int:
    """Run ``(index, config)`` pairs on the cluster at ``scheduler``; ``on_rows`` gets each finished chunk's rows.

    Parameters
    ----------
    configs : sequence of (int, SimulationConfig)
        The scenarios still to run, with their index in the full list.
    scheduler : str
        Dask scheduler address, ``tcp://HOST:PORT``.
    on_rows : callable
        Called with the :func:`gcs.sim.batch.result_row` dicts of a finished chunk, in completion order.
    timeout_s : float
        How long to try to reach the scheduler [s].

    Returns
    -------
    int
        How many workers the scheduler had when the run started.

    Raises
    ------
    ConfigError
        ``distributed`` not installed, or the scheduler not reachable (one line).
    """
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--scheduler needs the 'distributed' package: pip install '.[cluster]'") from None
    _probe(scheduler)
    try:
        client = Client(scheduler, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        workers = len(client.scheduler_info().get("workers", {}))
        if workers == 0:
            raise ConfigError(f"the Dask scheduler at {scheduler} has no workers")
        chunks = [list(configs[i:i + CHUNK]) for i in range(0, len(configs), CHUNK)]
        futures = [client.submit(_run_chunk, chunk, False, pure=False) for chunk in chunks]
        for future in as_completed(futures):
            on_rows([row for _, row in future.result()])
        return workers
    finally:
        client.close()


def _probe(scheduler: str) -> None:
    """Fail in one line, at once, when nothing listens at ``tcp://HOST:PORT`` (Dask itself retries until a timeout)."""
    import socket

    host, _, port = scheduler.removeprefix("tcp://").rpartition(":")
    if not scheduler.startswith("tcp://") or not host or not port.isdigit():
        raise ConfigError(f"--scheduler must be tcp://HOST:PORT, got {scheduler!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5.0).close()
    except OSError as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None


def plan_of(n: int, seed: int, duration_s: float, schemes: Sequence[str], control_rate_hz: float) -> dict:
    """The parameters that define a batch's scenario list (what a resumed run must share)."""
    return {"n": int(n), "seed": int(seed), "duration_s": float(duration_s), "schemes": list(schemes),
            "control_rate_hz": float(control_rate_hz)}


class ProgressFile:
    """``batch-progress.csv`` (rows as they finish) and ``batch-plan.json`` in ``out``.

    Parameters
    ----------
    out : Path
    plan : dict
        :func:`plan_of` of this batch.
    resume : bool
        Keep the rows already there (the plan must be the same); else start afresh.
    """

    def __init__(self, out: Path, plan: dict, resume: bool) -> None:
        self.path = out / PROGRESS_FILE
        plan_path = out / PLAN_FILE
        self.rows: dict[int, dict[str, Any]] = {}
        if resume:
            if not plan_path.exists() or not self.path.exists():
                raise ConfigError(f"--resume: no {PLAN_FILE} and {PROGRESS_FILE} in {out} to resume")
            try:
                old = json.loads(plan_path.read_text())
            except json.JSONDecodeError as exc:
                raise ConfigError(f"--resume: {plan_path} is not JSON: {exc}") from None
            if old != plan:
                raise ConfigError(f"--resume: {out} holds another batch ({old}), not {plan}")
            self.rows = {int(r["index"]): r for r in read_rows(self.path)}
        else:
            plan_path.write_text(json.dumps(plan, indent=1) + "\n")
            with self.path.open("w", newline="") as fh:
                csv.DictWriter(fh, fieldnames=BATCH_FIELDS, extrasaction="ignore").writeheader()

    def add(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append finished rows (flushed at once: an interrupted batch keeps them)."""
        rows = list(rows)
        with self.path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=BATCH_FIELDS, extrasaction="ignore")
            for row in rows:
                writer.writerow(row)
        for row in rows:
            self.rows[int(row["index"])] = dict(row)


def _parse(value: str) -> Any:
    if value in ("True", "False"):
        return value == "True"
    if value == "":
        return None
    try:
        number = float(value)
    except ValueError:
        return value
    return int(number) if number.is_integer() and "." not in value and "e" not in value.lower() else number


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a batch CSV with numbers parsed back (``nan`` stays a float); rows cut by an interruption skipped."""
    with path.open(newline="") as fh:
        rows = []
        for raw in csv.DictReader(fh):
            if None in raw.values() or raw.get("index") in (None, ""):
                continue  # a row cut short
            rows.append({k: _parse(v) for k, v in raw.items()})
    return rows


def same_results(a: Mapping[str, Any], b: Mapping[str, Any], ignore: Sequence[str] = ("sim_wall_s",)) -> bool:
    """Whether two batch rows hold the same results (floats bit-for-bit as written; NaN equals NaN)."""
    for key in BATCH_FIELDS:
        if key in ignore:
            continue
        x, y = a.get(key), b.get(key)
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True

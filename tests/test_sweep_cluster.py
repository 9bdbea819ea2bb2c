"""``gcs sweep --batch`` beyond one machine: a real local Dask cluster, and resuming an interrupted batch.

The cluster run must give the same per-scenario rows as the local one for the same seed (the same compiled
runs, only ``sim_wall_s`` differs); a resumed batch runs only what is missing and ends with the same rows.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.sim.cluster import PROGRESS_FILE, read_rows, same_results
from tests.support import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]


def _rows(path: Path) -> dict[int, dict]:
    return {int(r["index"]): r for r in read_rows(path)}


@pytest.mark.sim
def test_an_interrupted_batch_resumes_with_the_same_rows(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    args = ["sweep", "--batch", "12", "--seed", "3", "--duration", "1", "--jobs", "1"]
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert main([*args, "--out", str(whole)]) == 0
    assert main([*args, "--out", str(part)]) == 0
    progress = part / PROGRESS_FILE
    lines = progress.read_text().splitlines()
    progress.write_text("\n".join(lines[:6]) + "\n" + lines[6][:20])  # five rows and a row cut short
    (part / "batch.csv").unlink()
    assert main([*args, "--out", str(part), "--resume"]) == 0
    assert "resuming: 5 of 12 scenarios already" in capsys.readouterr().err
    a, b = _rows(whole / "batch.csv"), _rows(part / "batch.csv")
    assert sorted(a) == sorted(b) == list(range(12))
    assert all(same_results(a[i], b[i]) for i in a)
    # another plan in the folder: refused in one line
    assert main(["sweep", "--batch", "12", "--seed", "4", "--duration", "1", "--out", str(part), "--resume"]) == 2
    assert "--resume:" in capsys.readouterr().err


def _spawn(argv: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(argv, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env, start_new_session=True)


@pytest.mark.process
def test_a_local_dask_cluster_gives_the_local_rows(tmp_path: Path) -> None:
    pytest.importorskip("distributed", reason="distributed not installed (pip install '.[cluster]')")

    port = free_tcp_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [_spawn([*dask, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], tmp_path / "sched.log")]
    try:
        time.sleep(2.0)
        for k in range(2):
            procs.append(_spawn([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                                 "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
                                tmp_path / f"worker{k}.log"))
        args = ["sweep", "--batch", "24", "--seed", "1", "--duration", "2"]
        local, remote = tmp_path / "local", tmp_path / "cluster"
        assert main([*args, "--out", str(local)]) == 0
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # both workers registered
            if sum("Registered to" in (tmp_path / f"worker{k}.log").read_text() for k in range(2)) == 2:
                break
            time.sleep(0.5)
        run = subprocess.run([sys.executable, "-m", "gcs", *args, "--out", str(remote), "--scheduler", address],
                             capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert run.returncode == 0, run.stderr[-2000:]
        assert "Dask cluster at" in run.stdout and "(2 worker(s))" in run.stdout
        a, b = _rows(local / "batch.csv"), _rows(remote / "batch.csv")
        assert sorted(a) == sorted(b) == list(range(24))
        assert all(same_results(a[i], b[i]) for i in a)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.sim
def test_an_unreachable_scheduler_is_one_line(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    pytest.importorskip("distributed")
    code = main(["sweep", "--batch", "2", "--duration", "1", "--out", str(tmp_path), "--scheduler",
                 "tcp://127.0.0.1:9"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("gcs: error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")

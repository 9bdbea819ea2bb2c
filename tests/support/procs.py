"""The one wrapper of the project's programs (and other clients) as real child processes.

* :class:`Proc` -- a child process (stdout and stderr merged) whose lines a thread
  collects with their arrival time; waits for a line, stops with SIGTERM and then
  SIGKILL.  Every one is registered so that :func:`reap` (run by ``tests/conftest.py``
  after each test) kills whatever a test left running.
* :class:`LinkProc` -- a :class:`Proc` of ``python -m link`` that parses the ready line
  and reads its ``--stats-json`` document.
* :func:`start_sitl`, :func:`start_link`, :func:`start_fly` -- the three programs, ready.
* :func:`run_module`, :func:`run_demo` -- ``python -m MODULE ARGS`` to completion.
* :func:`processes`, :func:`running` -- stop the processes at the end of a block.

Timeouts are generous: the machine is shared and noisy.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tests.support.ports import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
#: How long a program may take to print its ready line [s].
STARTUP_TIMEOUT_S = 20.0

#: Every :class:`Proc` started and not yet reaped.
_STARTED: list[Proc] = []

Needle = str | re.Pattern[str] | Callable[[str], bool]


def _matcher(needle: Needle) -> Callable[[str], Any]:
    if isinstance(needle, str):
        return lambda line: needle in line
    if isinstance(needle, re.Pattern):
        return needle.search
    return needle


def rss_kb(pid: int) -> int:
    """Resident set size of a process [kB] (``VmRSS`` in /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


class Proc:
    """A child process; its output (stdout and stderr merged) is read line by line by a thread.

    :attr:`lines` holds the non-blank lines, :attr:`stamped` the same with their
    arrival time (``time.monotonic``).  ``env`` is added to the inherited environment.
    """

    def __init__(self, argv: list[str], name: str | None = None, cwd: Path | None = None,
                 env: dict[str, str] | None = None, stdin: int | None = subprocess.DEVNULL) -> None:
        self.name = name or Path(argv[2] if len(argv) > 2 and argv[1] == "-m" else argv[0]).name
        self.argv = argv
        self.lines: list[str] = []
        self.stamped: list[tuple[float, str]] = []
        self._cursor = 0
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(argv, cwd=cwd or ROOT, env=full_env, stdin=stdin, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        _STARTED.append(self)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            for part in raw.replace("\r", "\n").splitlines():
                if part.strip():
                    self.stamped.append((time.monotonic(), part))
                    self.lines.append(part)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def text(self) -> str:
        """Everything printed so far."""
        return "\n".join(self.lines)

    def _wait(self, needle: Needle, timeout: float, start: int) -> int:
        """Index of the first line from ``start`` on that matches; AssertionError on time-out or exit."""
        match = _matcher(needle)
        deadline = time.monotonic() + timeout
        seen = start
        while True:
            stamped = self.stamped
            for i in range(seen, len(stamped)):
                if match(stamped[i][1]):
                    return i
            seen = max(seen, len(stamped))
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.name}: no line matching {needle!r} within {timeout} s:\n"
                                     f"{self.text()[-4000:]}")
            if self.proc.poll() is not None:
                self._reader.join(1.0)
                if len(self.stamped) == seen:
                    raise AssertionError(f"{self.name} exited ({self.proc.returncode}) before a line matching "
                                         f"{needle!r}:\n{self.text()[-4000:]}")
            time.sleep(0.02)

    def wait_line(self, needle: Needle, timeout: float) -> tuple[float, str]:
        """The first line since the start matching ``needle``, with its arrival time."""
        return self.stamped[self._wait(needle, timeout, 0)]

    def wait_for(self, needle: Needle, timeout: float) -> str:
        """The first line after the one the previous :meth:`wait_for` returned that matches ``needle``."""
        i = self._wait(needle, timeout, self._cursor)
        self._cursor = i + 1
        return self.stamped[i][1]

    def send_line(self, text: str) -> None:
        """Write one line to the child's stdin (started with ``stdin=subprocess.PIPE``)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_kb(self) -> int:
        return rss_kb(self.pid)

    def wait(self, timeout: float) -> int:
        """Wait for the exit (``subprocess.TimeoutExpired`` after ``timeout``); the exit status."""
        rc = self.proc.wait(timeout)
        self._reader.join(2.0)
        return rc

    def stop(self, timeout: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """``sig`` (SIGTERM), then SIGKILL after ``timeout``; the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._reader.join(2.0)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL if still running."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)
        self._reader.join(2.0)

    # (after stop: above it, this name would hide the signal module from stop's default argument)
    def signal(self, signum: int) -> None:
        """Send ``signum`` if still running."""
        if self.alive():
            self.proc.send_signal(signum)


def reap() -> list[str]:
    """Kill every :class:`Proc` still running; the names of those that were."""
    left = []
    while _STARTED:
        p = _STARTED.pop()
        if p.alive():
            left.append(p.name)
            p.kill()
        elif p.proc.stdin is not None:
            p.proc.stdin.close()
        if p.proc.stdout is not None:
            p._reader.join(1.0)
            p.proc.stdout.close()
    return left


@contextmanager
def processes() -> Iterator[list[Proc]]:
    """A list to put processes in; every one still running is stopped afterwards."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            if p.alive():
                p.stop(5.0)


@contextmanager
def running(*procs: Proc) -> Iterator[None]:
    """Stop the processes at the end of the block (in reverse order)."""
    try:
        yield
    finally:
        for p in reversed(procs):
            p.stop()


# ---------------------------------------------------------------------------- the programs
def start_sitl(port: int | None = None, *args: str, autopilot: str = "ardupilot", url: str | None = None,
               env: dict[str, str] | None = None) -> Proc:
    """``python -m sitl_vehicle --autopilot A --mavlink URL`` (udpin:127.0.0.1:PORT), after its start-up line.

    ``url`` replaces the UDP one (e.g. ``tcpin:``); the process keeps it in ``.url``
    and the port in ``.port``, the start-up line in ``.ready_line``.
    """
    if url is None:
        url = f"udpin:127.0.0.1:{port or free_udp_port()}"
    p = Proc([PY, "-m", "sitl_vehicle", "--autopilot", autopilot, "--mavlink", url, "--status-interval", "0",
              *args], name="sitl_vehicle", env=env)
    p.url = url  # type: ignore[attr-defined]
    p.port = int(url.rsplit(":", 1)[1])  # type: ignore[attr-defined]
    p.ready_line = p.wait_line(f"sitl_vehicle: {autopilot}", STARTUP_TIMEOUT_S)[1]  # type: ignore[attr-defined]
    return p


#: The ready line of a single link: ``link: ground MODE:IP:PORT <-> vehicle MODE:IP:PORT``.
LINK_READY = re.compile(r"^link: ground (udp(?:in|out)):([\d.]+):(\d+) <-> vehicle (udp(?:in|out)):([\d.]+):(\d+)")
#: The ready line of ``--links N``.
MULTI_LINK_READY = re.compile(r"^link: (\d+) links, ground (\S+) <-> vehicle (\S+), ")


class LinkProc(Proc):
    """``python -m link ARGS`` (``--stats-json`` added when given), after its ready line.

    :attr:`ready` is the match of ``ready_pattern`` on that line, :attr:`ready_time` its arrival time.
    """

    def __init__(self, args: list[str], stats_json: Path | None = None,
                 ready_pattern: re.Pattern[str] = LINK_READY) -> None:
        argv = [PY, "-m", "link", *args]
        if stats_json is not None:
            argv += ["--stats-json", str(stats_json)]
        super().__init__(argv, name="link")
        self.stats_json = stats_json
        i = self._wait(ready_pattern, STARTUP_TIMEOUT_S, 0)
        self.ready_time, line = self.stamped[i]
        self.ready = ready_pattern.search(line)
        assert self.ready is not None

    @property
    def ground_addr(self) -> tuple[str, int]:
        """Where the ground station sends (the proxy's ground address on the ready line)."""
        return self.ready.group(2), int(self.ready.group(3))

    @property
    def vehicle_addr(self) -> tuple[str, int]:
        """The proxy's vehicle-side address as printed on the ready line."""
        return self.ready.group(5), int(self.ready.group(6))

    def stop_clean(self, sig: int = signal.SIGTERM) -> dict[str, Any] | None:
        """Stop with ``sig``, assert a clean exit (status 0, no traceback); the stats document if any."""
        rc = self.stop(10.0, sig)
        assert rc == 0, self.lines
        assert not any("Traceback" in line for line in self.lines), self.lines
        if self.stats_json is None:
            return None
        return json.loads(self.stats_json.read_text())


def start_link(ground_port: int, vehicle_port: int, *args: str) -> LinkProc:
    """``python -m link`` from udpin:127.0.0.1:GROUND to udpout:127.0.0.1:VEHICLE, after its ready line."""
    return LinkProc(["--ground", f"udpin:127.0.0.1:{ground_port}", "--vehicle", f"udpout:127.0.0.1:{vehicle_port}",
                     "--stats-interval", "0", *args])


def start_fly(connect: str, out: Path, *args: str, env: dict[str, str] | None = None) -> Proc:
    """``python -m gcs fly`` (not yet waited for)."""
    return Proc([PY, "-m", "gcs", "fly", "--connect", connect, "--out", str(out), *args], name="gcs", env=env)


def run_module(module: str, *args: str, timeout: float = 120.0, cwd: Path | None = None,
               env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``python -m MODULE ARGS`` to completion (killed after ``timeout``), output captured."""
    return subprocess.run([PY, "-m", module, *args], cwd=cwd or ROOT, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, env=env)


def run_demo(out: Path, *extra: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    """``python -m gcs demo --out OUT --quiet EXTRA`` to completion."""
    return run_module("gcs", "demo", "--out", str(out), "--quiet", *extra, timeout=timeout)


def no_stray_processes(out: Path) -> bool:
    """No process is still running with this run's output directory on its command line."""
    found = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    return found.stdout.strip() == ""


def summary_counters(sitl: Proc) -> dict[str, int]:
    """The ``sitl_vehicle: counters:`` line of the vehicle's exit summary as a dict."""
    for line in reversed(sitl.lines):
        if line.startswith("sitl_vehicle: counters:"):
            items = line.split(":", 2)[2].split()
            return {k: int(v) for k, v in (item.split("=") for item in items if "=" in item)}
    raise AssertionError(f"no counters line:\n{sitl.text()}")


def vehicle_counter(counters: dict[str, int], name: str) -> int:
    """``counters[name]`` from :func:`summary_counters`, 0 when absent (the vehicle prints only non-zero ones).

    AssertionError if no source file of ``sitl_vehicle`` names that counter, so a check
    that a counter stayed at zero cannot pass just because the counter was renamed.
    """
    quoted = f'"{name}"'
    if not any(quoted in f.read_text() for f in (ROOT / "sitl_vehicle").glob("*.py")):
        raise AssertionError(f"sitl_vehicle has no counter {name!r}")
    return counters.get(name, 0)

"""Real-time mode of the three programs (``--realtime``): SCHED_FIFO, locked memory, a CPU, a watchdog.

One implementation for ``link``, ``sitl_vehicle`` and ``gcs fly``.  It is a package of its own, a leaf
that imports nothing of the project, because ``link`` may import nothing of ``gcs`` or ``sitl_vehicle``
and ``gcs.flight`` nothing of ``sitl_vehicle`` (docs/architecture.md): no existing layer is importable
by all three.

:func:`enter`, in this order:

1. ``--cpu N``: pins the process to CPU ``N`` (``os.sched_setaffinity``), with or without real time;
2. sets ``RLIMIT_RTTIME`` (:data:`RTTIME_SOFT_S`, :data:`RTTIME_HARD_S`) *before* the policy changes:
   the kernel counts the CPU time a real-time thread uses without blocking; at the soft limit it sends
   ``SIGXCPU``, whose handler here puts every thread of the process back on the normal scheduler (one
   warning line, ``demoted`` in the report); at the hard limit (the handler could not run: a stuck C
   loop, the signal blocked) it sends ``SIGKILL``.  A runaway loop therefore holds its CPU at real-time
   priority for at most :data:`RTTIME_SOFT_S`, never freezes the machine;
3. ``SCHED_FIFO`` at the program's priority (:data:`PRIORITY`) with ``SCHED_RESET_ON_FORK`` (a child
   process starts on the normal scheduler);
4. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (ctypes): no page fault to disk in the loop.

Where a step is not permitted (no root, no ``CAP_SYS_NICE``, ``RLIMIT_RTPRIO`` 0, a container without
real-time bandwidth) the program says so in ONE warning line and runs on the normal scheduler; the
report (:meth:`RealtimeStatus.to_dict`) says what is on and why not.
"""

from __future__ import annotations

import ctypes
import os
import resource
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

#: SCHED_FIFO priority of each program: rate-monotonic (the link's sub-millisecond releases above the
#: vehicle's 1 kHz steps above the ground station's 100 Hz ticks), all below 50, the priority of the
#: kernel's threaded interrupt handlers.
PRIORITY = {"link": 48, "sitl_vehicle": 46, "gcs": 44}
#: RLIMIT_RTTIME soft limit [s]: CPU time without a blocking system call before SIGXCPU (demotion).
RTTIME_SOFT_S = 0.5
#: RLIMIT_RTTIME hard limit [s]: before SIGKILL (only if the SIGXCPU handler could not run).
RTTIME_HARD_S = 1.0

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RealtimeStatus:
    """What real-time mode was asked for and what is in force (``realtime`` in summary.json / stats JSON).

    Attributes
    ----------
    requested : bool
        ``--realtime`` was given.
    active : bool
        SCHED_FIFO is in force (False once demoted by the watchdog).
    priority : int or None
        The SCHED_FIFO priority (None when not active).
    locked : bool
        ``mlockall`` succeeded.
    cpu : int or None
        The CPU the process is pinned to (``--cpu``), None if not pinned.
    reason_if_not : str or None
        Why something asked for is not in force (None when all of it is).
    rttime_limit_s : list of float or None
        ``RLIMIT_RTTIME`` (soft, hard) [s] set for the watchdog.
    demoted : bool
        The watchdog (SIGXCPU) put the process back on the normal scheduler.
    """

    requested: bool = False
    active: bool = False
    priority: int | None = None
    locked: bool = False
    cpu: int | None = None
    reason_if_not: str | None = None
    rttime_limit_s: list[float] | None = None
    demoted: bool = False
    _warn: Callable[[str], None] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """The report (JSON-ready): every attribute above."""
        out = asdict(self)
        out.pop("_warn", None)
        return out

    def describe(self) -> str:
        """One line for a program's log: what is in force."""
        if not self.requested:
            return "real-time mode off" + (f" (cpu {self.cpu})" if self.cpu is not None else "")
        if not self.active:
            return f"real-time mode NOT active: {self.reason_if_not}"
        parts = [f"SCHED_FIFO {self.priority}", "memory locked" if self.locked else "memory NOT locked"]
        if self.cpu is not None:
            parts.append(f"cpu {self.cpu}")
        if self.rttime_limit_s:
            parts.append(f"RLIMIT_RTTIME {self.rttime_limit_s[0]:g}/{self.rttime_limit_s[1]:g} s")
        return "real-time mode: " + ", ".join(parts)


def parse_cpu(text: str) -> int:
    """A ``--cpu`` value: a CPU this process may run on.

    Raises
    ------
    ValueError
        Not an integer, or not among ``os.sched_getaffinity(0)`` (the message is one line).
    """
    try:
        cpu = int(text)
    except ValueError:
        raise ValueError(f"--cpu wants a CPU number, got {text!r}") from None
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(f"--cpu {cpu}: not one of this process's CPUs {allowed}")
    return cpu


#: The status whose process the SIGXCPU handler demotes (one per process).
_CURRENT: RealtimeStatus | None = None


def enter(priority: int, *, requested: bool = True, cpu: int | None = None,
          rttime_s: tuple[float, float] = (RTTIME_SOFT_S, RTTIME_HARD_S), lock: bool = True,
          warn: Callable[[str], None] | None = None) -> RealtimeStatus:
    """Put the calling process in real-time mode (see the module docstring); never raises for a refusal.

    Call it from the main thread before the threads that should share the priority are started (a
    thread inherits its creator's policy).

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority (1..99; :data:`PRIORITY` holds the programs').
    requested : bool
        False: only ``cpu`` is applied and the report says "not requested".
    cpu : int, optional
        Pin the process to this CPU.
    rttime_s : (float, float)
        ``RLIMIT_RTTIME`` soft and hard limits [s] (SIGXCPU then SIGKILL).
    lock : bool
        Lock the memory (``mlockall``).
    warn : callable, optional
        Receives the warning lines (what was refused; a demotion); default: stderr.

    Returns
    -------
    RealtimeStatus
    """
    global _CURRENT
    warn = warn or _stderr
    status = RealtimeStatus(requested=requested, _warn=warn)
    refused: list[str] = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            status.cpu = cpu
        except OSError as exc:
            refused.append(f"cpu {cpu}: {exc.strerror}")
    if not requested:
        status.reason_if_not = "not requested" + (f"; {refused[0]}" if refused else "")
        if refused:
            warn(f"warning: {refused[0]}")
        return status
    if not hasattr(os, "sched_setscheduler") or not hasattr(resource, "RLIMIT_RTTIME"):
        status.reason_if_not = f"not supported on {sys.platform}"
        warn(f"warning: real-time mode {status.reason_if_not}; the normal scheduler is used")
        return status
    soft_s, hard_s = rttime_s
    try:  # the watchdog first: never FIFO without it
        _, old_hard = resource.getrlimit(resource.RLIMIT_RTTIME)
        hard = int(hard_s * 1e6) if old_hard == resource.RLIM_INFINITY else min(int(hard_s * 1e6), old_hard)
        soft = min(int(soft_s * 1e6), hard - 1)
        resource.setrlimit(resource.RLIMIT_RTTIME, (soft, hard))
        status.rttime_limit_s = [soft / 1e6, hard / 1e6]
    except (OSError, ValueError) as exc:
        status.reason_if_not = f"cannot set RLIMIT_RTTIME: {exc}"
        warn(f"warning: real-time mode off ({status.reason_if_not}); the normal scheduler is used")
        return status
    if threading.current_thread() is threading.main_thread():
        _CURRENT = status
        signal.signal(signal.SIGXCPU, _on_sigxcpu)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))
        status.active = True
        status.priority = priority
    except OSError as exc:
        refused.append(f"SCHED_FIFO {priority} not permitted ({exc.strerror}; needs root or CAP_SYS_NICE)")
    if lock:
        error = _mlockall()
        if error is None:
            status.locked = True
        else:
            refused.append(f"mlockall: {error}")
    if refused:
        status.reason_if_not = "; ".join(refused)
        tail = "" if status.active else "; the normal scheduler is used"
        warn(f"warning: real-time mode: {status.reason_if_not}{tail}")
    return status


def leave() -> None:
    """The real-time part of the program is over (its loop ended): back on the normal scheduler, quietly.

    What follows (results, figures: seconds of CPU without a blocking call) must neither hold a CPU at
    real-time priority nor trip the watchdog.  The status keeps saying what was in force for the loop.
    """
    if not hasattr(os, "sched_getscheduler"):
        return
    try:
        policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    except OSError:
        return
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        demote()


def demote() -> None:
    """Put every thread of this process back on the normal scheduler (SCHED_OTHER)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def _on_sigxcpu(_signum: int, _frame: object) -> None:
    """The watchdog: RLIMIT_RTTIME's soft limit was reached; leave real-time mode, say so once."""
    demote()
    status = _CURRENT
    if status is None or status.demoted:
        return
    limit = status.rttime_limit_s[0] if status.rttime_limit_s else RTTIME_SOFT_S
    status.active = False
    status.demoted = True
    status.reason_if_not = f"demoted: {limit:g} s of CPU without blocking (RLIMIT_RTTIME)"
    if status._warn is not None:
        try:
            status._warn(f"warning: real-time mode {status.reason_if_not}; the normal scheduler is used")
        except (OSError, RuntimeError, ValueError):
            pass


def _mlockall() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``; None on success, else the reason."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            return None
        err = ctypes.get_errno()
        return f"{os.strerror(err)} (RLIMIT_MEMLOCK or CAP_IPC_LOCK)"
    except (OSError, AttributeError) as exc:
        return str(exc)


def _stderr(line: str) -> None:
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass

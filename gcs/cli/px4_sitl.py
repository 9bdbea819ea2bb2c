"""``gcs demo --px4-sitl DIR``: a user's PX4 SITL build (with PX4's SIH quadrotor) in place of ``sitl_vehicle``.

Its command line, its environment, its options' checks; the wait for it to be ready is the one of
:func:`gcs.cli.ardupilot_sitl.wait_until_ready` with PX4's conditions (:data:`PX4_READY`), the launch
:func:`gcs.cli.demo.run_px4_demo`.

    gcs fly --connect udpout:127.0.0.1:G  ->  link (G -> V, uplink tau, --vehicle udpin:127.0.0.1:14550)
        ->  DIR/bin/px4 -d -i 0 -w WORKDIR DIR/etc  (PX4's own flight stack, SIH physics, in a temporary
            working directory: PX4's default parameters every time)

``DIR`` is a PX4 SITL build directory (``PX4-Autopilot/build/px4_sitl_default``: ``bin/px4`` and ``etc/``).
PX4's SIH ("simulation in hardware") quadrotor runs inside the PX4 process itself, so no external
simulator is needed: airframe 10040 (``sihsim_quadx``), chosen by the environment PX4's start-up script
reads (:data:`PX4_ENV`).

PX4's start-up script starts its ground-station MAVLink instance on UDP 18570 (+ instance) and sends to
UDP 14550 on 127.0.0.1 (not configurable from outside its ROMFS), so the link listens on
127.0.0.1:14550.  PX4 binds all its MAVLink UDP ports (18570, 14580, 14280, 13030, 19450 + instance)
on every interface and no option sets their address: the demo says so once; run it inside a network
namespace of its own (``unshare -rn``) or behind a firewall to keep them off the network.

PX4 gives its threads SCHED_FIFO priorities where it may (as root it may); the demo starts it without
that right (:func:`without_realtime_priority`), so a runaway PX4 thread cannot freeze the machine and
PX4 runs under the normal scheduler like the other three processes.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import resource
from pathlib import Path

from gcs.config import ConfigError
from gcs.flight.mission import FlightConfig

#: The environment variable naming the build directory when ``--px4-sitl`` is given without one.
ENV_VAR = "PX4_SITL_DIR"
#: How to point the demo at a build (the one line printed when neither is given).
HOW_TO = (f"--px4-sitl needs a PX4 SITL build directory: give it (--px4-sitl PX4-Autopilot/build/px4_sitl_default, "
          f"holding bin/px4 and etc/) or set {ENV_VAR}")
#: What PX4's start-up script (etc/init.d-posix/rcS) reads: SIH quadrotor, no external simulator.
PX4_ENV = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "quadx"}
#: The UDP port PX4's ground-station MAVLink instance sends to, on 127.0.0.1 (its start-up script's).
GCS_REMOTE_PORT = 14550
#: The UDP port it listens on, for instance 0.
GCS_LOCAL_PORT = 18570
#: PX4's MAVLink UDP ports bound on every interface, for instance 0 (GCS, API/offboard, payload, gimbal, SIH).
UDP_PORTS_ANY_INTERFACE = (18570, 14580, 14280, 13030, 19450)

# Linux capability and prctl numbers (linux/capability.h, linux/prctl.h)
_CAP_SYS_NICE = 23
_PR_CAPBSET_DROP = 24


def resolve_build(given: str | None) -> Path:
    """The PX4 build directory: ``given`` or, when it is empty, ``$PX4_SITL_DIR``.

    Raises
    ------
    ConfigError
        Neither names one (:data:`HOW_TO`), or it lacks an executable ``bin/px4`` or ``etc/``.
    """
    from gcs.cli.ardupilot_sitl import named_path

    text, path = named_path(given, ENV_VAR, HOW_TO)
    if not path.is_dir():
        raise ConfigError(f"--px4-sitl {text}: no such directory; {HOW_TO}")
    px4 = path / "bin" / "px4"
    if not px4.is_file() or not os.access(px4, os.X_OK):
        raise ConfigError(f"--px4-sitl {text}: no executable bin/px4 in it (is it a px4_sitl build directory?)")
    if not (path / "etc" / "init.d-posix" / "rcS").is_file():
        raise ConfigError(f"--px4-sitl {text}: no etc/init.d-posix/rcS in it (is it a px4_sitl build directory?)")
    return path.resolve()


def px4_argv(build: Path, workdir: Path, instance: int = 0) -> list[str]:
    """PX4's SITL command line: daemon mode (no interactive shell), instance ``instance``, ``workdir``."""
    return [str(build / "bin" / "px4"), "-d", "-i", str(instance), "-w", str(workdir), str(build / "etc")]


def without_realtime_priority() -> None:
    """In the child before exec: no SCHED_FIFO/SCHED_RR for it or what it runs.

    RLIMIT_RTPRIO 0 bars an unprivileged process; root (CAP_SYS_NICE) ignores that limit, so the
    capability is also dropped from the bounding set, which takes it out of what root's exec gets.
    Where the drop is not permitted (no CAP_SETPCAP, e.g. an unprivileged user, who has no CAP_SYS_NICE
    to lose) the limit alone does it.
    """
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_CAPBSET_DROP, _CAP_SYS_NICE, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def check_options(args: argparse.Namespace, config: FlightConfig) -> None:
    """Refuse the demo options that configure ``sitl_vehicle`` (they do not exist on PX4).

    Raises
    ------
    ConfigError
        One line naming the options.
    """
    from gcs.cli.ardupilot_sitl import emulator_only_options

    refused = emulator_only_options(args, config, "PX4's parameters")
    if getattr(args, "ardupilot_sitl", None) is not None:
        refused.insert(0, "--ardupilot-sitl")
    if refused:
        raise ConfigError(f"--px4-sitl runs PX4, which these options do not configure: {', '.join(refused)}")

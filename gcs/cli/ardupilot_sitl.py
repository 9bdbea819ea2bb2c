"""``gcs demo --ardupilot-sitl PATH``: a user's ArduCopter SITL build in place of ``sitl_vehicle``.

Its command line, its options' checks and the wait for its EKF; the launch itself is
:func:`gcs.cli.demo.run_ardupilot_demo`.

    gcs fly --connect udpout:127.0.0.1:G  ->  link (G -> V, uplink tau, --vehicle udpin:127.0.0.1:V)
        ->  PATH --serial0 udpclient:127.0.0.1:V  (ArduCopter's own SITL, in a temporary working directory)

The launcher starts the link first (it listens for the vehicle), then ArduCopter, which sends its
MAVLink to the link's vehicle port; then it waits, through the link, until ArduCopter's EKF navigates
on GPS (:func:`wait_until_ready`, the conditions in :data:`READY_CONDITIONS`), and only then starts the
ground station with the same options as the plain demo.  Everything is stopped with SIGTERM at the end
(the ground station first), also on Ctrl-C or when one of them dies.  ArduCopter stays a child of this
process: its SITL exits by itself when its parent dies.

ArduPilot's SITL listens on every interface by default: SERIAL0 on TCP 5760 and SERIAL1/2/5-8 on TCP
5762.. (``tcp:N`` ports are bound without an address, i.e. INADDR_ANY), and its RC input on UDP 5501.
The launcher gives SERIAL0 a UDP client to 127.0.0.1 and turns the other TCP serial ports off
(``--serialN none``), so ArduCopter opens no TCP listener.  The RC-input port's address cannot be set
from ArduPilot's command line (``AP_RCProtocol_UDP`` binds 0.0.0.0); the launcher moves it to a free
port (``--rc-in-port``) and says so once (README, "Flying a real ArduPilot").
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from gcs.config import ConfigError
from gcs.flight.mission import FlightConfig

#: The environment variable naming the build when ``--ardupilot-sitl`` is given without a path.
ENV_VAR = "ARDUPILOT_SITL"
#: How to point the demo at a build (the one line printed when neither is given).
HOW_TO = (f"--ardupilot-sitl needs ArduCopter's SITL executable: give its path (--ardupilot-sitl "
          f"ARDUPILOT/build/sitl/bin/arducopter, a build of ArduPilot for the sitl board) or set {ENV_VAR}")
#: ArduPilot's SITL copter defaults, relative to the source tree the build sits in (build/sitl/bin/arducopter).
DEFAULTS_IN_TREE = Path("Tools/autotest/default_params/copter.parm")
#: Where ArduCopter starts: ArduPilot SITL's CMAC field (lat, lon [deg], alt AMSL [m], heading [deg]).
HOME = "-35.363261,149.165230,584,353"
#: ArduPilot SITL's serial ports that default to a TCP listener (``tcp:N``), apart from SERIAL0.
TCP_SERIALS = (1, 2, 5, 6, 7, 8)

# EKF_STATUS_FLAGS (MAVLink ardupilotmega dialect)
EKF_FLAGS = {
    "attitude": 1, "velocity_horiz": 2, "velocity_vert": 4, "pos_horiz_rel": 8, "pos_horiz_abs": 16,
    "pos_vert_abs": 32, "pos_vert_agl": 64, "const_pos_mode": 128, "pred_pos_horiz_rel": 256,
    "pred_pos_horiz_abs": 512, "uninitialized": 1024, "gps_glitching": 32768,
}
#: Every one of these EKF_STATUS_REPORT flags must be set: attitude, velocities, and horizontal position
#: relative and absolute (with their predictions), i.e. the EKF navigates on GPS (ArduPilot's autotest
#: ``wait_ekf_happy(require_absolute=True)`` asks for the same).
EKF_REQUIRED = ("attitude", "velocity_horiz", "velocity_vert", "pos_horiz_rel", "pos_horiz_abs", "pos_vert_abs",
                "pred_pos_horiz_rel", "pred_pos_horiz_abs")
#: None of these may be set: constant-position mode (no GPS aiding), not initialised, GPS glitching.
EKF_FORBIDDEN = ("const_pos_mode", "uninitialized", "gps_glitching")
GPS_FIX_TYPE_3D_FIX = 3
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
#: What the launcher waits for, in words (printed when it starts waiting and in summary.json).
READY_CONDITIONS = (
    f"EKF_STATUS_REPORT flags include {', '.join(EKF_REQUIRED)} and none of {', '.join(EKF_FORBIDDEN)}; "
    "GPS_RAW_INT fix_type >= 3 (3D fix); SYS_STATUS pre-arm check healthy"
)
#: The three messages the wait asks for (MAV_CMD_SET_MESSAGE_INTERVAL) and their ids.
READY_MESSAGES = {"EKF_STATUS_REPORT": 193, "GPS_RAW_INT": 24, "SYS_STATUS": 1}
#: PX4's conditions (``--px4-sitl``): PX4 sends no EKF_STATUS_REPORT; it sends LOCAL_POSITION_NED only with a
#: valid local position (src/modules/mavlink/streams/LOCAL_POSITION_NED.hpp) and sets SYS_STATUS's
#: pre-arm health bit when its checks let it arm in the current mode (streams/SYS_STATUS.hpp).
PX4_READY_CONDITIONS = ("LOCAL_POSITION_NED arriving (a valid local position); GPS_RAW_INT fix_type >= 3 (3D fix); "
                        "SYS_STATUS pre-arm check healthy")
PX4_READY_MESSAGES = {"LOCAL_POSITION_NED": 32, "GPS_RAW_INT": 24, "SYS_STATUS": 1}
#: Their rate while waiting [Hz].
READY_RATE_HZ = 2.0


def named_path(given: str | None, env_var: str, how_to: str) -> tuple[str, Path]:
    """What an option names (``given``) or, when it is empty, the environment variable ``env_var``: the text
    and its path (``~`` expanded).

    Raises
    ------
    ConfigError
        Neither names anything (``how_to``, one line).
    """
    text = given or os.environ.get(env_var, "")
    if not text:
        raise ConfigError(how_to)
    return text, Path(text).expanduser()


def resolve_executable(given: str | None) -> Path:
    """The ArduCopter executable: ``given`` or, when it is empty, ``$ARDUPILOT_SITL``.

    Raises
    ------
    ConfigError
        Neither names one (:data:`HOW_TO`), or the file is missing or not executable.
    """
    text, path = named_path(given, ENV_VAR, HOW_TO)
    if not path.is_file():
        raise ConfigError(f"--ardupilot-sitl {text}: no such file; {HOW_TO}")
    if not os.access(path, os.X_OK):
        raise ConfigError(f"--ardupilot-sitl {text}: not executable")
    return path.resolve()


def resolve_defaults(given: str | None, executable: Path) -> Path:
    """The defaults file: ``given``, else ArduPilot's copter defaults of the tree the build sits in.

    Raises
    ------
    ConfigError
        ``given`` is missing, or none was given and the build is not inside an ArduPilot tree.
    """
    if given:
        path = Path(given).expanduser()
        if not path.is_file():
            raise ConfigError(f"--ardupilot-defaults {given}: no such file")
        return path.resolve()
    for parent in executable.parents:
        candidate = parent / DEFAULTS_IN_TREE
        if candidate.is_file():
            return candidate
    raise ConfigError(f"--ardupilot-defaults FILE is needed: no {DEFAULTS_IN_TREE} above {executable} "
                      "(ArduPilot's SITL copter defaults are what ArduCopter's SITL normally runs with)")


def arducopter_argv(executable: Path, defaults: Path, vehicle_port: int, rc_in_port: int) -> list[str]:
    """ArduCopter's SITL command line: ``+`` model, real time, wiped EEPROM, MAVLink to the link on 127.0.0.1.

    ``--serial0 udpclient:127.0.0.1:PORT`` sends SERIAL0's MAVLink to the link's vehicle port (no TCP
    listener); ``--serialN none`` turns off the other serial ports that would listen on TCP on every
    interface; ``--rc-in-port`` moves the RC-input UDP port to a free one.
    """
    argv = [str(executable), "--model", "+", "--speedup", "1", "-w", "--defaults", str(defaults),
            "--home", HOME, "--serial0", f"udpclient:127.0.0.1:{vehicle_port}"]
    for n in TCP_SERIALS:
        argv += [f"--serial{n}", "none"]
    return argv + ["--rc-in-port", str(rc_in_port)]


def emulator_only_options(args: argparse.Namespace, config: FlightConfig, params_where: str) -> list[str]:
    """The demo options given that configure ``sitl_vehicle`` only (a real autopilot's SITL has its own).

    ``params_where`` says where that autopilot's parameters go instead (for ``--sitl-param``).
    """
    refused = []
    if getattr(args, "vehicles", 1) != 1:
        refused.append("--vehicles")
    if args.mass_error:
        refused.append("--mass-error")
    if args.noise_pos:
        refused.append("--noise-pos")
    if args.attitude_response != "paper":
        refused.append("--attitude-response")
    if args.sitl_param:
        refused.append(f"--sitl-param (put parameters in {params_where})")
    if getattr(args, "measurement_model", None) is not None or getattr(args, "measurement_param", None):
        refused.append("--measurement-model/--measurement-param (the autopilot has its own sensors and estimator)")
    if getattr(args, "plant_drag", None) is not None:
        refused.append("--plant-drag")
    if getattr(args, "onboard_reference", None) is not None or getattr(args, "reference_omega", None) is not None:
        refused.append("--onboard-reference/--reference-omega")
    if config.signing_key is not None:
        refused.append("signing (--signing-key-file / MAVLINK_SIGNING_KEY: the demo does not set up the "
                       "autopilot's signing)")
    return refused


def check_options(args: argparse.Namespace, config: FlightConfig) -> None:
    """Refuse the demo options that configure ``sitl_vehicle`` (they do not exist on ArduCopter).

    Raises
    ------
    ConfigError
        One line naming the option.
    """
    refused = emulator_only_options(args, config, "the --ardupilot-defaults file")
    if getattr(args, "autopilot", "ardupilot") != "ardupilot":
        refused.append("--autopilot px4")
    if refused:
        raise ConfigError(f"--ardupilot-sitl runs ArduCopter, which these options do not configure: "
                          f"{', '.join(refused)}")


# ------------------------------------------------------------------ the wait for the EKF
@dataclass
class ReadyState:
    """The latest of the three reports the wait reads, and what the vehicle said meanwhile."""

    ekf_flags: int | None = None
    gps_fix_type: int | None = None
    satellites: int | None = None
    prearm_healthy: bool | None = None
    statustexts: list[str] = field(default_factory=list)
    #: ``ardupilot`` (EKF_STATUS_REPORT's flags) or ``px4`` (a LOCAL_POSITION_NED instead).
    autopilot: str = "ardupilot"
    position_seen: bool = False

    def missing(self) -> list[str]:
        """What is still missing, in words (empty: ready)."""
        out = []
        if self.autopilot == "px4":
            if not self.position_seen:
                out.append("no LOCAL_POSITION_NED yet (no local position estimate)")
        elif self.ekf_flags is None:
            out.append("no EKF_STATUS_REPORT yet")
        else:
            lacking = [n for n in EKF_REQUIRED if not self.ekf_flags & EKF_FLAGS[n]]
            present = [n for n in EKF_FORBIDDEN if self.ekf_flags & EKF_FLAGS[n]]
            if lacking:
                out.append("EKF lacks " + ", ".join(lacking))
            if present:
                out.append("EKF in " + ", ".join(present))
        if self.gps_fix_type is None:
            out.append("no GPS_RAW_INT yet")
        elif self.gps_fix_type < GPS_FIX_TYPE_3D_FIX:
            out.append(f"GPS fix_type {self.gps_fix_type} (< 3D)")
        if self.prearm_healthy is None:
            out.append("no SYS_STATUS yet")
        elif not self.prearm_healthy:
            out.append("pre-arm checks failing")
        return out

    def describe(self) -> str:
        """The reports in one line."""
        if self.autopilot == "px4":
            estimate = "local position " + ("valid" if self.position_seen else "none")
        elif self.ekf_flags is None:
            estimate = "EKF flags none"
        else:
            estimate = f"EKF flags 0x{self.ekf_flags:04x} ({flag_names(self.ekf_flags)})"
        return (f"{estimate}, GPS fix_type {self.gps_fix_type}, {self.satellites} satellites, "
                f"pre-arm {'pass' if self.prearm_healthy else 'fail' if self.prearm_healthy is False else '?'}")


def flag_names(flags: int) -> str:
    """The EKF_STATUS_FLAGS set in ``flags``, by name."""
    return " ".join(name for name, bit in EKF_FLAGS.items() if flags & bit) or "-"


class NotReady(RuntimeError):
    """ArduCopter did not become ready in time (the message says what was missing)."""


def wait_until_ready(url: str, timeout_s: float, check_alive: Callable[[], None],
                     say: Callable[[str], None], progress_every_s: float = 5.0, autopilot: str = "ardupilot") -> dict:
    """Wait until the vehicle behind ``url`` navigates on GPS (:data:`READY_CONDITIONS`; PX4:
    :data:`PX4_READY_CONDITIONS`).

    Sends a GCS HEARTBEAT twice a second, asks for EKF_STATUS_REPORT, GPS_RAW_INT and SYS_STATUS at
    :data:`READY_RATE_HZ` (MAV_CMD_SET_MESSAGE_INTERVAL, again every 3 s until each has come), echoes
    the vehicle's STATUSTEXTs, says what is missing every ``progress_every_s``, and at the end puts the
    three messages back to the vehicle's default rate (interval 0).

    Parameters
    ----------
    url : str
        pymavlink connection string of the vehicle (here the link's ground port).
    timeout_s : float
        Give up after this long [s].
    check_alive : callable
        Called every poll; raises RuntimeError when a process died (ends the wait with it).
    say : callable
        Prints one line.
    autopilot : str
        ``ardupilot`` (ArduCopter) or ``px4``.

    Returns
    -------
    dict
        ``waited_s`` [s], ``first_heartbeat_s`` [s], ``ekf_flags``, ``ekf_flag_names``, ``gps_fix_type``,
        ``satellites``, ``statustexts`` (what the vehicle said meanwhile), ``conditions``.

    Raises
    ------
    NotReady
        Not ready within ``timeout_s`` (the message names what was missing and the last reports).
    """
    from gcs.flight.mavlink_client import VehicleClient

    px4 = autopilot == "px4"
    name, option = ("PX4", "--px4-ready-timeout") if px4 else ("ArduCopter", "--ardupilot-ready-timeout")
    conditions = PX4_READY_CONDITIONS if px4 else READY_CONDITIONS
    wanted = PX4_READY_MESSAGES if px4 else READY_MESSAGES
    client = VehicleClient(url)
    start = time.monotonic()
    state = ReadyState(autopilot=autopilot)
    seen: dict[str, object] = {}
    first_heartbeat = None
    next_hb = next_request = 0.0
    next_progress = start + progress_every_s
    say(f"demo: waiting up to {timeout_s:g} s for {name}'s EKF to use GPS: {conditions}")
    try:
        while True:
            now = time.monotonic()
            check_alive()
            if now >= next_hb:
                client.send_heartbeat()
                next_hb = now + 0.5
            client.poll()
            tel = client.telemetry
            if first_heartbeat is None and tel.heartbeat_time > float("-inf"):
                first_heartbeat = now - start
                say(f"demo: {name}'s first HEARTBEAT after {first_heartbeat:.1f} s")
            while tel.statustexts:
                _, _, text = tel.statustexts.popleft()
                state.statustexts.append(text)
                say(f"demo: {name} says: {text}")
            messages = client.conn.messages
            for kind in wanted:
                msg = messages.get(kind)
                if msg is not None and seen.get(kind) is not msg:
                    seen[kind] = msg
                    _take(state, kind, msg)
            if first_heartbeat is not None and now >= next_request and len(seen) < len(wanted):
                for kind, msg_id in wanted.items():
                    if kind not in seen:
                        client.send_command(511, (msg_id, 1e6 / READY_RATE_HZ))  # MAV_CMD_SET_MESSAGE_INTERVAL
                next_request = now + 3.0
            missing = state.missing()
            if not missing:
                waited = now - start
                say(f"demo: {name} ready after {waited:.1f} s: {state.describe()}")
                return {
                    "waited_s": waited,
                    "first_heartbeat_s": first_heartbeat,
                    "ekf_flags": state.ekf_flags,
                    "ekf_flag_names": flag_names(state.ekf_flags or 0),
                    "gps_fix_type": state.gps_fix_type,
                    "satellites": state.satellites,
                    "statustexts": state.statustexts,
                    "conditions": conditions,
                }
            if now - start > timeout_s:
                heard = "no HEARTBEAT at all" if first_heartbeat is None else state.describe()
                prearm = [t for t in state.statustexts if t.startswith("PreArm")]
                raise NotReady(f"{name}'s EKF did not use GPS within {timeout_s:g} s "
                               f"({option}): {'; '.join(missing)}; last reports: {heard}"
                               + (f"; last pre-arm message: {prearm[-1]}" if prearm else ""))
            if now >= next_progress:
                flags = "" if state.ekf_flags is None else f" (EKF flags 0x{state.ekf_flags:04x})"
                say(f"demo: still waiting ({now - start:.0f} s): {'; '.join(missing)}{flags}")
                next_progress = now + progress_every_s
            client.wait_readable(0.1)
    finally:
        for msg_id in wanted.values():  # back to the vehicle's own rates
            try:
                client.send_command(511, (msg_id, 0.0))
            except OSError:
                pass
        client.close()


def _take(state: ReadyState, name: str, msg: object) -> None:
    """Update ``state`` from one report."""
    if name == "EKF_STATUS_REPORT":
        state.ekf_flags = int(msg.flags)
    elif name == "GPS_RAW_INT":
        state.gps_fix_type = int(msg.fix_type)
        state.satellites = int(msg.satellites_visible)
    elif name == "LOCAL_POSITION_NED":
        state.position_seen = True
    elif name == "SYS_STATUS" and state.autopilot == "px4":
        # PX4 sets only the health bit, when its checks let it arm in the current mode
        state.prearm_healthy = bool(msg.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK)
    elif name == "SYS_STATUS":
        bit = MAV_SYS_STATUS_PREARM_CHECK
        present = bool(msg.onboard_control_sensors_present & bit)
        # ArduPilot sets the bit present and enabled, and healthy when its pre-arm checks pass
        state.prearm_healthy = (not present) or bool(msg.onboard_control_sensors_enabled & bit
                                                    and msg.onboard_control_sensors_health & bit)

"""``gcs demo``: the paper's setup as three OS processes on 127.0.0.1.

    gcs fly --connect udpout:127.0.0.1:G  ->  link (G -> V, uplink tau)  ->  sitl_vehicle udpin:127.0.0.1:V

The launcher picks free ports, starts the vehicle and the link, waits for
their ready lines, runs the ground station, then stops the others
(SIGTERM, then SIGKILL), also on Ctrl-C or when one of them dies, and says
which one died.  Afterwards it simulates the same settings offline and
writes a side-by-side (comparison.png, keys ``offline_*`` in summary.json).

With ``--vehicles N`` it is still three processes: ``sitl_vehicle --vehicles N`` (ports V..V+N-1),
``link --links N`` (ground ports G..G+N-1) and one ``gcs fly`` with N ``--connect`` (:mod:`gcs.flight.fleet`);
no offline side-by-side then.

With ``--ardupilot-sitl PATH`` a user's ArduCopter SITL build takes the place of ``sitl_vehicle``
(:func:`run_ardupilot_demo`, with :mod:`gcs.cli.ardupilot_sitl`); with ``--px4-sitl DIR`` a user's PX4
SITL build with PX4's SIH quadrotor (:func:`run_px4_demo`, with :mod:`gcs.cli.px4_sitl`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from gcs.flight.mission import FlightConfig


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port_block(count: int, avoid: range = range(0)) -> int:
    """The first of ``count`` consecutive UDP ports on 127.0.0.1 that are all free right now (none in ``avoid``)."""
    for _ in range(200):
        base = free_udp_port()
        if base + count > 65535 or (base < avoid.stop and avoid.start < base + count):
            continue
        held = []
        try:
            for port in range(base, base + count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(sock)
                sock.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for sock in held:
                sock.close()
    raise RuntimeError(f"no block of {count} free consecutive UDP ports on 127.0.0.1")


@dataclass
class Child:
    """A child process whose stderr is echoed with a prefix and watched for a ready line."""

    name: str
    argv: list[str]
    ready_marker: str | None
    log_path: Path
    proc: subprocess.Popen | None = None
    ready: threading.Event = field(default_factory=threading.Event)
    lines: list[str] = field(default_factory=list)
    #: Peak resident set size seen while it ran (VmHWM) [MiB].
    peak_rss_mib: float | None = None
    #: CPU time (user + system) last seen in /proc [s], and the wall time it ran until then [s].
    cpu_s: float | None = None
    wall_s: float | None = None
    #: Working directory of the process (None: the demo's own).
    cwd: Path | None = None
    #: Environment variables added to the demo's own.
    env: dict[str, str] = field(default_factory=dict)
    #: Called in the child between fork and exec (e.g. :func:`gcs.cli.px4_sitl.without_realtime_priority`).
    preexec: Callable[[], None] | None = None

    def start(self, echo: bool) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **self.env)
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            bufsize=1,
            cwd=self.cwd,
            preexec_fn=self.preexec,  # noqa: PLW1509 - a prctl/setrlimit before exec, nothing threaded
        )
        threading.Thread(target=self._pump, args=(echo,), daemon=True).start()
        threading.Thread(target=self._watch_memory, daemon=True).start()

    def _watch_memory(self) -> None:
        """Sample the child's peak RSS (Linux /proc) until it exits."""
        assert self.proc is not None
        path = Path(f"/proc/{self.proc.pid}/status")
        stat = Path(f"/proc/{self.proc.pid}/stat")
        ticks = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        started = time.monotonic()
        while self.proc.poll() is None:
            try:
                for line in path.read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        self.peak_rss_mib = int(line.split()[1]) / 1024.0
                fields = stat.read_text().rsplit(")", 1)[1].split()
                self.cpu_s = (int(fields[11]) + int(fields[12])) / ticks  # utime + stime
                self.wall_s = time.monotonic() - started
            except (OSError, ValueError, IndexError):
                pass
            time.sleep(0.5)

    @property
    def cpu_percent(self) -> float | None:
        """CPU used while it ran, in % of one core (sampled every 0.5 s)."""
        if self.cpu_s is None or not self.wall_s:
            return None
        return 100.0 * self.cpu_s / self.wall_s

    def _pump(self, echo: bool) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        with self.log_path.open("w") as log:
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                self.lines.append(line.rstrip("\n"))
                if self.ready_marker is None or self.ready_marker in line:
                    self.ready.set()
                if echo and ("\r" not in line):
                    sys.stderr.write(f"[{self.name}] {line}")
                    sys.stderr.flush()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(2.0)
        return self.proc.returncode


def _why(child: Child) -> str:
    """Which process died and why (exit code or signal, and its last line)."""
    tail = [ln for ln in child.lines[-5:] if ln.strip()]
    code = child.proc.returncode
    if code is not None and code < 0:
        try:
            how = f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"was killed by signal {-code}"
    else:
        how = f"exited with code {code}"
    return f"{child.name} {how}" + (f"; its last line: {tail[-1]}" if tail else "")


def write_key_file(out: Path, key: bytes) -> Path:
    """The signing key as hex in ``out/signing.key``, mode 0600 (the children read it; never on argv)."""
    path = out / "signing.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key.hex() + "\n")
    os.chmod(path, 0o600)
    return path


def run_demo(args: argparse.Namespace, config: FlightConfig) -> int:
    """Launch the three processes, fly, shut down, compare with the offline simulation.

    Parameters
    ----------
    args : argparse.Namespace
        ``gcs demo``'s options (plant, link and the ones passed on to ``gcs fly``).
    config : FlightConfig
        The flight's settings (controller, duration, rate, out, signing key).

    Returns
    -------
    int
        130 interrupted; 4 a process died, no summary, or a child other than the ground station exited
        unclean; else the ground station's exit code.
    """
    if getattr(args, "px4_sitl", None) is not None:  # a user's PX4 SITL build instead of sitl_vehicle
        return run_px4_demo(args, config)
    if getattr(args, "ardupilot_sitl", None) is not None:  # a user's ArduCopter SITL build instead of sitl_vehicle
        return run_ardupilot_demo(args, config)
    from gcs.cli.options import measurement_config

    # refuse a bad --measurement-param before anything starts (ConfigError: one line, exit 2)
    measurement_config(getattr(args, "measurement_model", None), getattr(args, "measurement_param", None))
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    key_file = write_key_file(out, config.signing_key) if config.signing_key is not None else None
    vehicles = getattr(args, "vehicles", 1)
    vehicle_port, ground_ports = allocate_ports(vehicles)
    uplink = config.controller.tau if args.uplink_delay is None else args.uplink_delay
    autopilot = getattr(args, "autopilot", "ardupilot")
    vehicle = _vehicle_child(args, out, vehicle_port, vehicles, autopilot, key_file)
    # one link process, one link per vehicle (``link --links N``: ports + k, stats link_stats-K.json)
    links = [_link_child(args, out, uplink, ground_ports[0], vehicle_port, vehicles)]
    ground = _ground_child(args, config, ground_ports, autopilot, key_file)
    where = _where_line(vehicle_port, ground_ports, uplink, args.downlink_delay)
    run = run_processes(vehicle, links, ground, where, echo=not args.quiet)
    summary = _flown_summary(run, ground, out)
    if isinstance(summary, int):
        return summary
    if vehicles > 1:  # the fleet's summary is per vehicle: no single offline side-by-side
        return _finish_fleet(summary, out, run.codes)
    return _finish_single(args, config, summary, uplink, run.codes)


def _flown_summary(run: ProcessRun, ground: Child, out: Path) -> dict | int:
    """The ground station's summary.json with how the processes ended, or the demo's exit code when there is none.

    130 when interrupted, 4 when a process died or the ground station wrote no summary.
    """
    if run.interrupted:
        return 130
    if run.died:
        return 4
    summary_path = out / "summary.json"
    if not summary_path.exists():
        print(f"demo: the ground station wrote no summary: {_why(ground)} (exit codes {run.codes})", file=sys.stderr)
        return 4
    summary = json.loads(summary_path.read_text())
    summary["exit_codes"] = run.codes
    summary["peak_rss_mib"] = {c.name: c.peak_rss_mib for c in run.children}
    summary["cpu_percent"] = {c.name: c.cpu_percent for c in run.children}
    return summary


def allocate_ports(vehicles: int) -> tuple[int, list[int]]:
    """Free UDP ports on 127.0.0.1: the vehicles' first port and the ground ports (blocks of ``vehicles``).

    Returns
    -------
    vehicle_port : int
        Vehicle k listens on ``vehicle_port + k``.
    ground_ports : list of int
        The link's ground side of vehicle k (outside the vehicles' block).
    """
    vehicle_port = free_udp_port_block(vehicles) if vehicles > 1 else free_udp_port()
    ground_port = free_udp_port_block(vehicles, range(vehicle_port, vehicle_port + vehicles)) if vehicles > 1 \
        else free_udp_port()
    return vehicle_port, [ground_port + k for k in range(vehicles)]


def _vehicle_child(args: argparse.Namespace, out: Path, vehicle_port: int, vehicles: int, autopilot: str,
                   key_file: Path | None) -> Child:
    """The ``sitl_vehicle`` process: ``vehicles`` vehicles from ``vehicle_port`` on, with the plant options."""
    vehicle_argv = [sys.executable, "-m", "sitl_vehicle", "--mavlink", f"udpin:127.0.0.1:{vehicle_port}",
                    "--seed", str(args.seed)]
    if vehicles > 1:  # one process, one 1 kHz loop for all of them (docs/architecture.md, many vehicles)
        vehicle_argv += ["--vehicles", str(vehicles), "--spacing", str(args.spacing), "--status-interval", "0"]
    vehicle_argv += ["--autopilot", autopilot]
    if key_file is not None:
        vehicle_argv += ["--signing-key-file", str(key_file)]
    if args.mass_error is not None:
        vehicle_argv += ["--mass-error", str(args.mass_error)]
    if args.noise_pos:
        vehicle_argv += ["--noise-pos", str(args.noise_pos)]
    if args.attitude_response != "paper":
        vehicle_argv += ["--attitude-response", args.attitude_response]
    if args.measurement_model is not None:
        vehicle_argv += ["--measurement-model", args.measurement_model]
    elif args.measurement_param:
        vehicle_argv += ["--measurement-model", "gps"]
    for param in args.measurement_param or ():
        vehicle_argv += ["--param", param]
    if getattr(args, "plant_drag", None) is not None:
        vehicle_argv += ["--drag", str(args.plant_drag)]
    if args.onboard_reference is not None:
        vehicle_argv += ["--onboard-reference", args.onboard_reference]
    if args.reference_omega is not None:
        vehicle_argv += ["--reference-omega", str(args.reference_omega)]
    for param in args.sitl_param:
        vehicle_argv += ["--param", param]
    if args.realtime:
        vehicle_argv.append("--realtime")
    return Child("sitl_vehicle", vehicle_argv, "sitl_vehicle:", out / "sitl_vehicle.log")


def _ground_child(args: argparse.Namespace, config: FlightConfig, ground_ports: list[int], autopilot: str,
                  key_file: Path | None) -> Child:
    """The ``gcs fly`` process: one ``--connect`` per ground port, the flight's settings passed on."""
    gcs_argv = [
        sys.executable,
        "-m",
        "gcs",
        "fly",
        *[arg for port in ground_ports for arg in ("--connect", f"udpout:127.0.0.1:{port}")],
        "--autopilot",
        autopilot,
        "--scheme",
        config.controller.scheme,
        "--tau",
        str(config.controller.tau),
        "--duration",
        str(config.duration_s),
        "--rate",
        str(config.rate_hz),
        "--out",
        str(config.out),
    ]
    for flag, value in (
        ("--k", args.k),
        ("--b", args.b),
        ("--c", args.c),
        ("--max-tilt-deg", args.max_tilt_deg),
        ("--config", args.config),
        ("--hover-thrust", args.hover_thrust),
        ("--laps", args.laps),
        ("--telemetry-timeout", args.telemetry_timeout),
        ("--link-loss-wait", args.link_loss_wait),
        ("--on-link-loss", args.on_link_loss),
        ("--on-failure", getattr(args, "on_failure", None)),
        ("--landing-timeout", args.landing_timeout),
        ("--stream-rate", config.stream_rate_hz),
        ("--min-stream-rate", config.min_stream_rate_hz),
        ("--stream-rate-grace", config.stream_rate_grace_s),
        ("--signing-key-file", key_file),
        ("--attitude-lag", args.attitude_lag),
        ("--vehicle-latency", getattr(args, "vehicle_latency", None)),
        ("--attitude-cascade", None if getattr(args, "attitude_cascade", None) is None
         else ",".join(f"{v:g}" for v in args.attitude_cascade)),
        ("--measurement-filter", getattr(args, "measurement_filter", None)),
        ("--drag", getattr(args, "drag", None)),
        ("--fail-position-error", config.failure_criterion.max_position_error_m),
        ("--fail-position-time", config.failure_criterion.position_error_time_s),
        ("--fail-tilt-time", config.failure_criterion.tilt_time_s),
        ("--fail-window", config.failure_criterion.window_s),
        ("--geofence-margin", config.failure_criterion.geofence_margin_m),
        ("--live", getattr(args, "live", None)),
        ("--velocity-offset", getattr(args, "velocity_offset", None)),
    ):
        if value is not None:
            gcs_argv += [flag, str(value)]
    for flag, on in (
        ("--quiet", args.quiet),
        ("--estimate-bias", args.estimate_bias),
        ("--estimate-drag", getattr(args, "estimate_drag", None)),
        ("--velocity-map", getattr(args, "velocity_map", None)),
        ("--robust", getattr(args, "robust", None)),
        ("--measure-delay", args.measure_delay),
        ("--identify-attitude-lag", args.identify_attitude_lag),
        ("--no-set-failsafe", args.no_set_failsafe),
        ("--restore-failsafe", args.restore_failsafe),
        ("--realtime", args.realtime),
    ):
        if on:
            gcs_argv.append(flag)
    return Child("gcs", gcs_argv, None, config.out / "gcs.log")


def _where_line(vehicle_port: int, ground_ports: list[int], uplink: float, downlink: float) -> str:
    """The line saying where the vehicles and the link listen, and the delays [s] (printed in ms)."""
    vehicles = len(ground_ports)
    ports = f"{vehicle_port}" if vehicles == 1 else f"{vehicle_port}-{vehicle_port + vehicles - 1}"
    grounds = ", ".join(f"udpin:127.0.0.1:{port}" for port in ground_ports)
    return (f"demo: sitl_vehicle on udpin:127.0.0.1:{ports}, link ground {grounds} "
            f"(uplink {uplink * 1000:.0f} ms, downlink {downlink * 1000:.0f} ms)")


@dataclass
class ProcessRun:
    """How the processes ended.

    Attributes
    ----------
    died : str or None
        Which process died (or did not become ready) and why; None if none did.
    interrupted : bool
        Ctrl-C stopped the demo.
    codes : dict of str to int or None
        Exit code of every process started (by name).
    children : list of Child
        The processes started (the ground station last, if it was started).
    """

    died: str | None
    interrupted: bool
    codes: dict[str, int | None]
    children: list[Child]


def start_when_ready(child: Child, echo: bool, timeout_s: float = 20.0) -> None:
    """Start a child and wait for its ready line; RuntimeError if it dies or takes longer than ``timeout_s`` [s]."""
    child.start(echo=echo)
    deadline = time.monotonic() + timeout_s
    while not child.ready.wait(0.1):
        if not child.alive():
            raise RuntimeError(_why(child))
        if time.monotonic() > deadline:
            raise RuntimeError(f"{child.name} did not become ready within {timeout_s:g} s")


def watch_until_exit(ground: Child, others: list[Child]) -> None:
    """Wait while the ground station runs; RuntimeError as soon as one of the ``others`` dies."""
    while ground.alive():
        for child in others:
            if not child.alive():
                raise RuntimeError(_why(child))
        time.sleep(0.1)
    time.sleep(0.2)  # let the echo thread drain


def run_processes(vehicle: Child, links: list[Child], ground: Child, where: str, echo: bool,
                  start_order: Sequence[Child] | None = None,
                  before_ground: Callable[[], None] | None = None) -> ProcessRun:
    """Start the vehicle and the links, then the ground station; watch them; stop all of them.

    ``start_order`` (default: the vehicle, then the links) is the order they are started in, each
    after the previous one's ready line; ``before_ground`` runs after that, before the ground
    station starts (a RuntimeError from it stops everything, as a death does).  The ground station
    is stopped first, with 15 s to hand over to LAND and write its records; the others get 5 s each
    (SIGTERM, then SIGKILL), in the reverse order of their start.
    """
    order = list(start_order) if start_order is not None else [vehicle, *links]
    children = list(order)
    died = None
    interrupted = False
    try:
        for child in order:
            start_when_ready(child, echo)
        if before_ground is not None:
            before_ground()
        print(where, file=sys.stderr)
        ground.start(echo=True)
        children.append(ground)
        watch_until_exit(ground, [vehicle, *links])
    except KeyboardInterrupt:
        interrupted = True
        print("demo: interrupted, stopping the processes", file=sys.stderr)
    except RuntimeError as exc:
        died = str(exc)
        print(f"demo: {died}; stopping the others", file=sys.stderr)
    finally:
        # the ground station first, with time to hand over to LAND and write its records
        codes = {c.name: c.stop(15.0 if c is ground else 5.0) for c in reversed(children)}
    return ProcessRun(died, interrupted, codes, children)


def _exit_code(codes: dict[str, int | None]) -> int:
    """The ground station's exit code if every other process exited 0, else 4."""
    clean = all(code == 0 for name, code in codes.items() if name != "gcs")
    return codes.get("gcs", 1) if clean else 4


def _finish_fleet(summary: dict, out: Path, codes: dict[str, int | None]) -> int:
    """A fleet: write the summary with the process figures, print the fleet line; the exit code."""
    from gcs.flight.fleet import fleet_line
    from gcs.report.results import write_json

    write_json(out / "summary.json", summary)
    print(f"demo: {fleet_line(summary, out)}; exit codes {codes}")
    return _exit_code(codes)


def _finish_single(args: argparse.Namespace, config: FlightConfig, summary: dict, uplink: float,
                   codes: dict[str, int | None]) -> int:
    """One vehicle: add the link statistics and the offline side-by-side, write, print the RMS line; the exit code."""
    out = config.out
    link_stats = out / "link_stats.json"
    if link_stats.exists():
        summary["link_stats"] = json.loads(link_stats.read_text())
    if not args.no_offline:
        plant = {
            "uplink": uplink,
            "downlink": args.downlink_delay,
            "jitter": args.jitter,
            "mass_error": args.mass_error,
            "noise_pos": args.noise_pos,
            "attitude_response": args.attitude_response,
            "measurement_model": args.measurement_model,
            "measurement_param": args.measurement_param,
            "drag_per_s": args.plant_drag,
            "autopilot": args.autopilot,
            "onboard_reference": args.onboard_reference,
            "reference_omega": args.reference_omega,
        }
        summary.update(_offline_side_by_side(config, out, plant))
        summary["plant"] = plant
    from gcs.report.results import write_json

    write_json(out / "summary.json", summary)
    rms = summary.get("rms_position_error_m")
    off = summary.get("offline_rms_position_error_m")
    line = f"demo: real-time RMS {rms * 1000:.2f} mm" if rms is not None else "demo: real-time RMS n/a"
    if off is not None:
        line += f", offline RMS {off * 1000:.2f} mm"
        ratio = summary.get("rms_ratio_realtime_to_offline")
        line += f", ratio {ratio:.2f}" if ratio is not None else ", ratio n/a (no real-time RMS)"
    line += f"; exit codes {codes}; results in {out}/"
    print(line)
    return _exit_code(codes)


def _offline_side_by_side(config: FlightConfig, out: Path, plant: dict) -> dict:
    """Simulate the flight's settings offline; comparison.png and offline_* keys."""
    import numpy as np

    from gcs.cli.options import measurement_config
    from gcs.control.robust import robust_controller, vehicle_model_for
    from gcs.flight.mission import FLIGHT_COLUMNS
    from gcs.report.metrics import COLUMNS
    from gcs.report.results import write_json, write_series
    from gcs.sim.offline import SimulationConfig, config_summary, simulate
    from sitl_vehicle.params import OnboardGains, VehicleParams
    from sitl_vehicle.response import AIRFRAMES, ATTITUDE_RESPONSE_MODELS, Airframe

    response = plant.get("attitude_response", "paper")
    model = ATTITUDE_RESPONSE_MODELS[response]
    drag = plant.get("drag_per_s")
    airframe = AIRFRAMES.get(response, Airframe(0.0, 0.0))  # as the SITL takes its preset (sitl_vehicle.cli)
    mass_error = plant.get("mass_error")
    controller = config.controller
    if config.robust:  # as the flight does once it knows the autopilot (gcs.flight.mission)
        controller = robust_controller(controller, vehicle_model_for(plant.get("autopilot", "ardupilot")))
    onboard = {k: v for k, v in (("reference", plant.get("onboard_reference")),
                                 ("reference_omega_rad_s", plant.get("reference_omega"))) if v is not None}
    sim_config = SimulationConfig(
        controller=controller,
        vehicle=VehicleParams(drag_per_s=airframe.drag_per_s if drag is None else drag),
        duration_s=config.duration_s,
        control_rate_hz=config.rate_hz,
        uplink_delay_s=plant.get("uplink"),
        downlink_delay_s=plant.get("downlink", 0.0),
        jitter_s=plant.get("jitter", 0.0),
        mass_error=airframe.mass_error if mass_error is None else mass_error,
        noise_pos_m=plant.get("noise_pos", 0.0),
        measure_delay=config.measure_delay or config.robust,
        attitude_tc_s=model.input_tc_s if model.first_order else 0.0,
        attitude_model=None if model.first_order else model,
        onboard=OnboardGains(**onboard),
        failure_criterion=config.failure_criterion,
        measurement=measurement_config(plant.get("measurement_model"), plant.get("measurement_param")),
    )
    print("demo: offline simulation of the same settings ...", file=sys.stderr)
    result = simulate(sim_config)
    offline_dir = out / "offline"
    offline_dir.mkdir(exist_ok=True)
    write_series(offline_dir / "timeseries.csv", result.series, COLUMNS)
    off_summary = config_summary(sim_config)
    off_summary.update(result.metrics.as_dict())
    write_json(offline_dir / "summary.json", off_summary)
    flown = np.genfromtxt(out / "timeseries.csv", delimiter=",", skip_header=1, ndmin=2)
    from gcs.report import figures

    assert FLIGHT_COLUMNS[: len(COLUMNS)] == COLUMNS
    figures.plot_comparison(
        {"real time (3 processes)": flown[:, : len(COLUMNS)], "offline simulation": result.series},
        COLUMNS,
        out / "comparison.png",
    )
    m = result.metrics
    summary = json.loads((out / "summary.json").read_text())
    flown_rms = summary.get("rms_position_error_m")
    ratio = flown_rms / m.rms_position_error_m if flown_rms and m.rms_position_error_m else None
    return {
        "offline_rms_position_error_m": m.rms_position_error_m,
        "offline_max_position_error_m": m.max_position_error_m,
        "offline_rms_yaw_error_rad": m.rms_yaw_error_rad,
        "offline_bounded": m.bounded,
        "offline_failure": m.failure,
        "rms_ratio_realtime_to_offline": ratio,
    }


def _link_child(args: argparse.Namespace, out: Path, uplink: float, ground_port: int, vehicle_port: int,
                count: int, vehicle_mode: str = "udpout") -> Child:
    """The link process: ``count`` links from ground ports ``ground_port + k`` to ``vehicle_port + k``.

    ``vehicle_mode`` ``udpin``: the link listens on the vehicle port (a vehicle that sends first, like
    ArduCopter's ``--serial0 udpclient:``).
    """
    argv = [
        sys.executable, "-m", "link",
        "--ground", f"udpin:127.0.0.1:{ground_port}",
        "--vehicle", f"{vehicle_mode}:127.0.0.1:{vehicle_port}",
        "--uplink-delay", str(uplink),
        "--downlink-delay", str(args.downlink_delay),
        "--stats-json", str(out / "link_stats.json"),
        "--jitter", str(args.jitter),
        "--loss", str(args.loss),
        "--duplicate", str(args.duplicate),
        "--seed", str(args.seed),
    ]
    if count > 1:
        argv += ["--links", str(count)]
    if getattr(args, "link_spin_ms", None) is not None:
        argv += ["--spin-ms", str(args.link_spin_ms)]
    if getattr(args, "realtime", False):
        argv.append("--realtime")
    return Child("link", argv, "link:", out / "link.log")


# ------------------------------------------------------------------ --ardupilot-sitl
@dataclass
class AutopilotSitl:
    """A real autopilot's SITL in place of ``sitl_vehicle``: how to start it and what to call it."""

    #: Child and exit-code name (``arducopter``, ``px4``).
    child: str
    #: How the demo's lines name it (``ArduCopter``, ``PX4``).
    label: str
    #: The ground station's profile and the readiness conditions (``ardupilot``, ``px4``).
    autopilot: str
    argv: list[str]
    workdir: Path
    #: The UDP port the link's vehicle side listens on (127.0.0.1).
    vehicle_port: int
    ready_timeout_s: float
    #: What summary.json and ``<key>.json`` record of it, under this key (``ardupilot_sitl``, ``px4_sitl``).
    key: str
    record: dict
    #: One-line notes printed before it starts (the sockets it binds on every interface).
    notes: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)
    preexec: Callable[[], None] | None = None
    #: Its own logs, moved from its working directory into the results (``(workdir, out) -> path``).
    keep_logs: Callable[[Path, Path], Path | None] | None = None


def run_ardupilot_demo(args: argparse.Namespace, config: FlightConfig) -> int:
    """The link, ArduCopter, the wait for its EKF, then the ground station; everything stopped at the end.

    Returns
    -------
    int
        2 bad options; 130 interrupted; 4 a process died, ArduCopter did not become ready, no summary, or
        the link or ArduCopter exited unclean; else the ground station's exit code.
    """
    from gcs.cli.ardupilot_sitl import arducopter_argv, check_options, resolve_defaults, resolve_executable

    executable = resolve_executable(args.ardupilot_sitl)
    defaults = resolve_defaults(args.ardupilot_defaults, executable)
    check_options(args, config)
    vehicle_port = free_udp_port()
    rc_in_port = free_udp_port()
    workdir = Path(tempfile.mkdtemp(prefix="gcs-demo-arducopter-"))
    argv = arducopter_argv(executable, defaults, vehicle_port, rc_in_port)
    sitl = AutopilotSitl(
        "arducopter", "ArduCopter", "ardupilot", argv, workdir, vehicle_port, args.ardupilot_ready_timeout,
        "ardupilot_sitl", {"executable": str(executable), "argv": argv, "defaults": str(defaults),
                           "workdir": str(workdir), "rc_in_port": rc_in_port},
        notes=(f"demo: ArduCopter {executable} in {workdir} (defaults {defaults}), MAVLink to "
               f"udpclient:127.0.0.1:{vehicle_port}",
               f"demo: note: ArduPilot binds its RC-input UDP port on every interface (no option sets its "
               f"address); moved to {rc_in_port}"),
        keep_logs=_keep_logs)
    return _run_autopilot_sitl(args, config, sitl)


def run_px4_demo(args: argparse.Namespace, config: FlightConfig) -> int:
    """The link, PX4 (SIH), the wait for its position estimate, then the ground station; all stopped at the end.

    Returns
    -------
    int
        2 bad options; 130 interrupted; 4 a process died, PX4 did not become ready, no summary, or the link or
        PX4 exited unclean; else the ground station's exit code.
    """
    from gcs.cli.px4_sitl import (
        GCS_LOCAL_PORT,
        GCS_REMOTE_PORT,
        PX4_ENV,
        UDP_PORTS_ANY_INTERFACE,
        check_options,
        px4_argv,
        resolve_build,
        without_realtime_priority,
    )
    from gcs.config import ConfigError
    from gcs.flight.mavlink_client import ConnectionFailed, probe_bind

    build = resolve_build(args.px4_sitl)
    check_options(args, config)
    try:
        probe_bind(f"udpin:127.0.0.1:{GCS_REMOTE_PORT}")
    except ConnectionFailed as exc:
        raise ConfigError(f"--px4-sitl: {exc} (a ground station such as QGroundControl?); PX4 sends its "
                          "ground-station MAVLink there, so the link must listen on it") from None
    workdir = Path(tempfile.mkdtemp(prefix="gcs-demo-px4-"))
    argv = px4_argv(build, workdir)
    ports = ", ".join(str(p) for p in UDP_PORTS_ANY_INTERFACE)
    sitl = AutopilotSitl(
        "px4", "PX4", "px4", argv, workdir, GCS_REMOTE_PORT, args.px4_ready_timeout, "px4_sitl",
        {"build": str(build), "argv": argv, "env": PX4_ENV, "workdir": str(workdir),
         "gcs_ports": {"px4_listens": GCS_LOCAL_PORT, "px4_sends_to": GCS_REMOTE_PORT},
         "realtime_priority": "withheld (RLIMIT_RTPRIO 0, CAP_SYS_NICE dropped)"},
        notes=(f"demo: PX4 {build} (SIH quadrotor, airframe {PX4_ENV['PX4_SYS_AUTOSTART']}) in {workdir}, "
               f"MAVLink from UDP {GCS_LOCAL_PORT} to 127.0.0.1:{GCS_REMOTE_PORT}; no real-time priority",
               f"demo: note: PX4 binds its MAVLink UDP ports ({ports}) on every interface and no option sets "
               "their address: keep them off a network with a namespace (unshare -rn) or a firewall"),
        env=PX4_ENV, preexec=without_realtime_priority, keep_logs=_keep_px4_logs)
    return _run_autopilot_sitl(args, config, sitl)


def _run_autopilot_sitl(args: argparse.Namespace, config: FlightConfig, sitl: AutopilotSitl) -> int:
    """The link, the autopilot's SITL, the wait until it is ready, then the ground station; all stopped at the end."""
    from gcs.cli.ardupilot_sitl import NotReady, wait_until_ready

    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    ground_port = free_udp_port()
    uplink = config.controller.tau if args.uplink_delay is None else args.uplink_delay
    link = _link_child(args, out, uplink, ground_port, sitl.vehicle_port, 1, vehicle_mode="udpin")
    vehicle = Child(sitl.child, sitl.argv, None, out / f"{sitl.child}.log", cwd=sitl.workdir, env=sitl.env,
                    preexec=sitl.preexec)
    ground = _ground_child(args, config, [ground_port], sitl.autopilot, None)
    for line in sitl.notes:
        print(line, file=sys.stderr)
    print(f"demo: link ground udpin:127.0.0.1:{ground_port} (uplink {uplink * 1000:.0f} ms, downlink "
          f"{args.downlink_delay * 1000:.0f} ms), vehicle udpin:127.0.0.1:{sitl.vehicle_port}", file=sys.stderr)
    ready: dict = {}

    def wait() -> None:
        def check_alive() -> None:
            for child in (link, vehicle):
                if not child.alive():
                    raise RuntimeError(_why(child))

        try:
            ready.update(wait_until_ready(f"udpout:127.0.0.1:{ground_port}", sitl.ready_timeout_s, check_alive,
                                          lambda line: print(line, file=sys.stderr, flush=True),
                                          autopilot=sitl.autopilot))
        except NotReady as exc:
            raise RuntimeError(str(exc)) from None

    try:
        run = run_processes(vehicle, [link], ground, f"demo: {sitl.label} ready; starting the ground station",
                            echo=not args.quiet, start_order=(link, vehicle), before_ground=wait)
    finally:
        logs = sitl.keep_logs(sitl.workdir, out) if sitl.keep_logs else None
        shutil.rmtree(sitl.workdir, ignore_errors=True)
    record = dict(sitl.record, ready=ready or None, logs=str(logs) if logs else None)
    (out / f"{sitl.key}.json").write_text(json.dumps(record, indent=1) + "\n")
    from gcs.report.results import write_json

    summary = _flown_summary(run, ground, out)
    if isinstance(summary, int):
        return summary
    summary[sitl.key] = record
    link_stats = out / "link_stats.json"
    if link_stats.exists():
        summary["link_stats"] = json.loads(link_stats.read_text())
    write_json(out / "summary.json", summary)
    rms = summary.get("rms_position_error_m")
    rms_text = "n/a" if rms is None else f"{rms * 1000:.1f} mm"
    print(f"demo: {sitl.label}: RMS position error {rms_text}, max "
          f"{(summary.get('max_position_error_m') or 0) * 1000:.1f} mm, max tilt "
          f"{summary.get('max_tilt_deg') or 0:.1f} deg, bounded {summary.get('bounded')}; exit codes {run.codes}; "
          f"results in {out}/")
    return autopilot_sitl_exit_code(run.codes, sitl.child)


def autopilot_sitl_exit_code(codes: dict[str, int | None], child: str = "arducopter") -> int:
    """The ground station's code if the link exited 0 and the autopilot 0 or by our SIGTERM; else 4."""
    clean = codes.get("link") == 0 and codes.get(child) in (0, -signal.SIGTERM)
    return codes.get("gcs", 1) if clean else 4


def _move_logs(workdir: Path, out: Path, source: str, target_name: str) -> Path | None:
    """Move an autopilot's own logs (``workdir/source``) to ``out/target_name``; None if it wrote none."""
    logs = workdir / source
    if not logs.is_dir():
        return None
    target = out / target_name
    shutil.rmtree(target, ignore_errors=True)
    shutil.move(str(logs), str(target))
    return target


def _keep_px4_logs(workdir: Path, out: Path) -> Path | None:
    """PX4's own logs (``log/`` of its working directory: ulogs) to ``out/px4-logs``."""
    return _move_logs(workdir, out, "log", "px4-logs")


def _keep_logs(workdir: Path, out: Path) -> Path | None:
    """ArduCopter's own logs (``logs/`` of its working directory) to ``out/ardupilot-logs``."""
    return _move_logs(workdir, out, "logs", "ardupilot-logs")

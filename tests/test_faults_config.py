"""Bad configuration and exposure: a clear message, a non-zero exit, never a traceback; loopback by default.

Covered for the programs they apply to (``gcs fly``, ``sitl_vehicle``, ``link``):
unstable predictor gains, a tau the measured round trip contradicts (a
warning with both numbers), an unreachable or silent endpoint (named in the
message), a port in use, an unknown connection string, a missing or
unreadable config file, a missing or empty signing key file, and binding
outside 127.0.0.1 (works, with a warning).
"""

from __future__ import annotations

import re
import socket
import subprocess
from pathlib import Path

import pytest

from tests.support import free_udp_port, processes, run_module, start_link, start_sitl

PROGRAMS = {"gcs": ["gcs", "fly"], "sitl_vehicle": ["sitl_vehicle"], "link": ["link"]}


def _run(program: str, *args: str, timeout: float = 40.0) -> subprocess.CompletedProcess[str]:
    module, *sub = PROGRAMS[program]
    return run_module(module, *sub, *args, timeout=timeout)


def _assert_clean_failure(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    text = proc.stderr + proc.stdout
    assert proc.returncode != 0, text
    assert "Traceback" not in text, text
    for needle in needles:
        assert needle in text, (needle, text)


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("config")
    binary = d / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage")
    broken = d / "broken.toml"
    broken.write_text("[controller\ntau = \n")
    empty_key = d / "empty.key"
    empty_key.write_text("\n")
    return {"missing": d / "missing.toml", "directory": d, "binary": binary, "broken": broken,
            "empty_key": empty_key}


@pytest.mark.parametrize("program", ["gcs", "sitl_vehicle"])
@pytest.mark.parametrize("which", ["missing", "directory", "binary", "broken"])
@pytest.mark.process
def test_missing_or_unreadable_config_file(program: str, which: str, bad_files: dict[str, Path],
                                           tmp_path: Path) -> None:
    path = bad_files[which]
    proc = _run(program, "--config", str(path), *(["--out", str(tmp_path)] if program == "gcs" else []))
    assert proc.returncode == 2
    _assert_clean_failure(proc, str(path))
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("program", ["gcs", "sitl_vehicle"])
@pytest.mark.parametrize("which", ["missing", "empty_key"])
@pytest.mark.process
def test_bad_signing_key_file(program: str, which: str, bad_files: dict[str, Path], tmp_path: Path) -> None:
    path = bad_files[which]
    proc = _run(program, "--signing-key-file", str(path), *(["--out", str(tmp_path)] if program == "gcs" else []))
    assert proc.returncode == 2
    _assert_clean_failure(proc, str(path))


@pytest.mark.parametrize(("program", "args", "needle"), [
    ("gcs", ["--connect", "carrier-pigeon:1"], "connection string"),
    ("gcs", ["--connect", "udpout:127.0.0.1:99999"], "connection string"),
    ("sitl_vehicle", ["--mavlink", "serial:/dev/ttyS0:57600"], "--mavlink"),
    ("link", ["--ground", "carrier-pigeon:1"], "--ground"),
    ("link", ["--vehicle", "udpout:127.0.0.1:0"], "--vehicle"),
    ("link", ["--blackout", "soon"], "--blackout"),
])
@pytest.mark.process
def test_unknown_connection_string(program: str, args: list[str], needle: str, tmp_path: Path) -> None:
    proc = _run(program, *args, *(["--out", str(tmp_path)] if program == "gcs" else []))
    _assert_clean_failure(proc, needle)


@pytest.mark.process
def test_unstable_predictor_gains(tmp_path: Path) -> None:
    proc = _run("gcs", "--tau", "0.2", "--k", "8", "--out", str(tmp_path))
    assert proc.returncode == 2
    _assert_clean_failure(proc, "Lemma 3", "pi/2")


@pytest.mark.parametrize("program", ["gcs", "sitl_vehicle", "link"])
@pytest.mark.process
def test_port_in_use(program: str, tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        url = f"udpin:127.0.0.1:{port}"
        args = {"gcs": ["--connect", url, "--out", str(tmp_path)], "sitl_vehicle": ["--mavlink", url],
                "link": ["--ground", url]}[program]
        proc = _run(program, *args)
    _assert_clean_failure(proc, str(port))
    assert "in use" in proc.stderr, proc.stderr


@pytest.mark.process
def test_silent_and_unreachable_endpoints_are_named(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:  # bound, never answers
        silent.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{silent.getsockname()[1]}"
        proc = _run("gcs", "--connect", url, "--connect-timeout", "1.5", "--out", str(tmp_path))
    _assert_clean_failure(proc, url, "HEARTBEAT")
    nobody = f"udpout:127.0.0.1:{free_udp_port()}"  # nobody there: ICMP port unreachable
    proc = _run("gcs", "--connect", nobody, "--connect-timeout", "1.5", "--out", str(tmp_path))
    _assert_clean_failure(proc, nobody)
    far = "udpout:192.0.2.1:14550"  # TEST-NET-1: no route from a loopback-only machine, or silence
    proc = _run("gcs", "--connect", far, "--connect-timeout", "1.5", "--out", str(tmp_path))
    _assert_clean_failure(proc, far)
    assert "warning" in proc.stderr and "not a loopback address" in proc.stderr


@pytest.mark.process
@pytest.mark.realtime
def test_tau_contradicted_by_the_measured_round_trip(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    with processes() as procs:
        procs.append(start_sitl(vehicle_port))
        procs.append(start_link(ground_port, vehicle_port, "--uplink-delay", "0.1"))
        proc = run_module("gcs", "fly", "--connect", f"udpout:127.0.0.1:{ground_port}", "--tau", "0.3",
                          "--duration", "1", "--out", str(tmp_path), timeout=60)
    assert "Traceback" not in proc.stderr
    m = re.search(r"warning: configured tau (\d+\.\d) ms but the measured round trip is (\d+\.\d) ms", proc.stderr)
    assert m is not None, proc.stderr
    assert float(m.group(1)) == 300.0 and abs(float(m.group(2)) - 100.0) < 10.0


# ---------------------------------------------------------------------------- exposure
@pytest.mark.unit
def test_loopback_by_default() -> None:
    from gcs.cli import build_parser
    from gcs.flight.mavlink_client import VehicleClient
    from link.cli import DEFAULT_GROUND, DEFAULT_VEHICLE
    from sitl_vehicle.cli import DEFAULT_URL

    assert DEFAULT_URL.startswith("udpin:127.0.0.1:")
    assert DEFAULT_GROUND.startswith("udpin:127.0.0.1:") and DEFAULT_VEHICLE.startswith("udpout:127.0.0.1:")
    args = build_parser().parse_args(["fly"])
    assert args.connect == ["udpout:127.0.0.1:14550"]  # repeatable (a fleet); one vehicle by default
    # the ground station's udpout socket ends up bound to 127.0.0.1 (connected to its peer), not 0.0.0.0
    client = VehicleClient(f"udpout:127.0.0.1:{free_udp_port()}")
    try:
        assert client.conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        client.close()


@pytest.mark.process
def test_binding_elsewhere_is_explicit_and_warned(tmp_path: Path) -> None:
    port = free_udp_port()
    with processes() as procs:
        sitl = start_sitl(port, "--mavlink", f"udpin:0.0.0.0:{free_udp_port()}")
        procs.append(sitl)
        link = start_link(0, port, "--ground", "udpin:0.0.0.0:0")
        procs.append(link)
        warned_sitl = "not a loopback address" in sitl.text()
        warned_link = "reachable from the network" in link.text()
    proc = _run("gcs", "--connect", f"udpin:0.0.0.0:{free_udp_port()}", "--connect-timeout", "1",
                "--out", str(tmp_path))
    assert warned_sitl and warned_link
    _assert_clean_failure(proc, "warning", "non-loopback")

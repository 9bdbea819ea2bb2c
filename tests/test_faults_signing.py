"""MAVLink 2 signing: with a key, strangers can neither arm, nor change mode, nor move the vehicle.

``sitl_vehicle --signing-key-file FILE`` and ``gcs fly`` with ``MAVLINK_SIGNING_KEY``
(both conventions: 64 hex digits, or a passphrase hashed with SHA-256 as
MAVProxy does).  An attacker on the vehicle's own port, with no key or a
wrong one, sends arm, disarm, mode changes, setpoints and parameter writes,
replays the ground station's signed frames (read from its .tlog) and forges
frames with far-future timestamps; meanwhile the signed ground station flies
normally.  Every refusal is counted and reported; the key shows up nowhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections import Counter
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs.protocol import signing as gcs_signing
from sitl_vehicle import signing as sitl_signing
from tests.support import (
    MavClient,
    free_udp_port,
    processes,
    start_fly,
    start_link,
    start_sitl,
    summary_counters,
    tlog_messages,
    vehicle_counter,
)

PASSPHRASE = "correct horse battery staple"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
M = mavutil.mavlink


@pytest.mark.parametrize("module", [gcs_signing, sitl_signing])
@pytest.mark.unit
def test_key_conventions(module: object, tmp_path: Path) -> None:
    assert module.key_from_text(PASSPHRASE + "\n") == KEY  # MAVProxy: sha256(passphrase)
    assert module.key_from_text(KEY.hex().upper()) == KEY  # 64 hex digits: the key itself
    key_file = tmp_path / "key"
    key_file.write_text(KEY.hex())
    key_file.chmod(0o644)
    assert module.load_key(str(key_file), {}) == (KEY, str(key_file))
    assert "chmod 600" in module.key_file_warning(str(key_file))
    key_file.chmod(0o600)
    assert module.key_file_warning(str(key_file)) is None
    assert module.load_key(None, {"MAVLINK_SIGNING_KEY": PASSPHRASE}) == (KEY, "MAVLINK_SIGNING_KEY")
    assert module.load_key(None, {}) == (None, None)
    for bad in ({"MAVLINK_SIGNING_KEY": "  "},):
        with pytest.raises(module.SigningKeyError):
            module.load_key(None, bad)
    with pytest.raises(module.SigningKeyError, match="cannot read"):
        module.load_key(str(tmp_path / "missing"), {})


def _signed_parser(key: bytes) -> tuple[object, object]:
    """A pymavlink parser with the hardened guard installed (as the vehicle has it)."""

    class _Conn:
        def __init__(self) -> None:
            from pymavlink.dialects.v20 import ardupilotmega as d

            self.mav = d.MAVLink(None, 1, 1)
            self.mav.robust_parsing = True

        def setup_signing(self, key: bytes, sign_outgoing: bool, allow_unsigned_callback: object) -> None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = sign_outgoing
            self.mav.signing.allow_unsigned_callback = allow_unsigned_callback
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    conn = _Conn()
    guard = sitl_signing.install(conn, key, Counter())
    return conn.mav, guard


def _sender(key: bytes | None, sysid: int = 255, timestamp: int | None = None) -> object:
    from pymavlink.dialects.v20 import ardupilotmega as d

    mav = d.MAVLink(None, sysid, 190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp if timestamp is not None else int((time.time() - 1420070400) * 1e5)
    return mav


@pytest.mark.unit
def test_guard_refuses_unsigned_bad_replayed_and_is_not_locked_out_by_forgeries() -> None:
    mav, guard = _signed_parser(KEY)
    good = _sender(KEY)
    arm = good.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    first = bytes(arm.pack(good))
    assert mav.parse_buffer(first)[0].get_type() == "COMMAND_LONG"
    assert mav.parse_buffer(first)[0].get_type() == "BAD_DATA"  # the same frame again: a replay
    assert guard.counters["signing_replay"] == 1
    # unsigned: refused, except HEARTBEAT
    plain = _sender(None)
    assert mav.parse_buffer(bytes(plain.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain)))[
        0].get_type() == "BAD_DATA"
    assert mav.parse_buffer(bytes(plain.heartbeat_encode(6, 8, 0, 0, 0).pack(plain)))[0].get_type() == "HEARTBEAT"
    assert guard.counters["signing_unsigned"] == 1
    # a wrong key with the real sender's ids and a far-future timestamp: refused, and it must not poison the
    # stream (pymavlink's own check would store that timestamp first and then refuse every genuine frame)
    forger = _sender(hashlib.sha256(b"guess").digest(), timestamp=(1 << 48) - 16)
    forged = bytes(forger.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(forger))
    assert mav.parse_buffer(forged)[0].get_type() == "BAD_DATA"
    assert guard.counters["signing_bad_signature"] == 1
    later = bytes(good.command_long_encode(1, 1, 176, 0, 1, 20, 0, 0, 0, 0, 0).pack(good))
    assert mav.parse_buffer(later)[0].get_type() == "COMMAND_LONG"
    # a new stream an hour old is refused
    old = _sender(KEY, sysid=200, timestamp=int((time.time() - 1420070400 - 3600) * 1e5))
    assert mav.parse_buffer(bytes(old.heartbeat_encode(6, 8, 0, 0, 0).pack(old)))[0].get_type() == "HEARTBEAT"
    assert mav.parse_buffer(bytes(old.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(old)))[
        0].get_type() == "BAD_DATA"
    assert guard.counters["signing_stale"] == 2  # (the HEARTBEAT too, then let through as unsigned)


class _Attacker(MavClient):
    """Someone on the vehicle's port: no key, or a wrong one; impersonates the ground station's ids."""

    def __init__(self, port: int, key: bytes | None) -> None:
        super().__init__(port, key=key)
        self.received = 0

    def attack(self) -> None:
        mav = self.master.mav
        mav.heartbeat_send(6, 8, 0, 0, 0)
        mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 20, 0, 0, 0, 0, 0)
        mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 2989, 0, 0, 0, 0, 0)  # force arm
        mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)  # force disarm
        mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)  # LAND
        mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)
        q = [0.966, 0.259, 0.0, 0.0]  # 30 deg of roll
        mav.set_attitude_target_send(0, 1, 1, 7, q, 0, 0, 0, 0.0)
        mav.param_set_send(1, 1, b"GUID_TIMEOUT", 0.1, M.MAV_PARAM_TYPE_REAL32)

    def drain(self) -> None:
        """Count whatever the vehicle sent us (nothing, if it never took us for a peer)."""
        while True:
            try:
                self.master.port.recv(65535)
            except OSError:  # (BlockingIOError: nothing more)
                return
            self.received += 1


def _raw_frames(tlog: Path, mtype: str) -> list[bytes]:
    """The ground station's own signed frames of one type, as they went out."""
    frames = (bytes(m.get_msgbuf()) for _, m in tlog_messages(tlog)
              if m.get_type() == mtype and m.get_srcSystem() == 255)
    return [f for f in frames if f[0] == 0xFD and f[2] & 1]  # MAVLink 2, signed


@pytest.mark.process
@pytest.mark.realtime
def test_attacker_without_the_key_is_refused_while_the_signed_gcs_flies(tmp_path: Path) -> None:
    vehicle_port, ground_port = free_udp_port(), free_udp_port()
    key_file = tmp_path / "vehicle.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    out = tmp_path / "fly"
    gcs_env = dict(os.environ, MAVLINK_SIGNING_KEY=KEY.hex())
    with processes() as procs:
        sitl = start_sitl(vehicle_port, "--signing-key-file", str(key_file), "--param", "GUID_TIMEOUT=1")
        procs.append(sitl)
        procs.append(start_link(ground_port, vehicle_port, "--uplink-delay", "0.1"))
        # a signed observer on the vehicle's port
        obs = MavClient(vehicle_port, source_system=251, key=KEY, keepalive=True)
        strangers = [_Attacker(vehicle_port, None), _Attacker(vehicle_port, hashlib.sha256(b"wrong").digest())]
        # before the flight: nobody without the key can arm or switch mode
        for _ in range(10):
            for a in strangers:
                a.attack()
            obs.pump(0.1)
        hb = obs.latest["HEARTBEAT"]
        assert hb.custom_mode == 0 and not hb.base_mode & 128, hb
        assert not [a for _, a in obs.acks if a.target_system == 255]
        # the signed ground station flies while the strangers keep at it
        gcs = start_fly(f"udpout:127.0.0.1:{ground_port}", out, "--duration", "12", env=gcs_env)
        procs.append(gcs)
        gcs.wait_line("armed in", 30.0)
        tlog = out / "flight.tlog"
        replayed = 0
        end = time.monotonic() + 9.0
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while time.monotonic() < end:
            for a in strangers:
                a.attack()
                a.drain()
            frames = _raw_frames(tlog, "SET_ATTITUDE_TARGET")[-50:] + _raw_frames(tlog, "COMMAND_LONG")
            for frame in frames:  # replay the ground station's own signed frames
                raw.sendto(frame, ("127.0.0.1", vehicle_port))
                replayed += 1
            obs.pump(0.05)
        rc = gcs.wait(60.0)
        obs.pump(1.0)
        for a in strangers:
            a.drain()
        assert sitl.stop() == 0
        counters = summary_counters(sitl)
        for a in strangers:
            a.close()
        raw.close()
    summary = json.loads((out / "summary.json").read_text())
    print(f"\nsigning: GCS RMS {summary['rms_position_error_m'] * 100:.2f} cm, {replayed} frames replayed, "
          f"vehicle counters {counters}, GCS refused {summary['rejected']}")
    # the signed ground station flew normally
    assert rc == 0 and summary["bounded"] is True and summary["signing"] is True
    assert summary["rms_position_error_m"] < 0.03
    # the strangers changed nothing: one arming, GUIDED_NOGPS then LAND (both the GCS's), no crash
    assert counters["arm"] == 1 and counters["mode_change"] == 2 and vehicle_counter(counters, "crash") == 0
    assert vehicle_counter(counters, "param_set") == 2  # GUID_OPTIONS and FS_GCS_ENABLE, by the ground station
    # ... every refusal counted, by reason, and reported (rate-limited STATUSTEXT)
    assert counters["signing_unsigned"] > 50 and counters["signing_bad_signature"] > 50
    assert counters["signing_replay"] > 0.5 * replayed
    assert any("Signing: rejected" in text for _, text in obs.texts)
    # nothing leaked to them: they were never taught as peers, so no telemetry went their way
    assert all(a.received == 0 for a in strangers), [a.received for a in strangers]
    # the key is nowhere: not in any output, not in the summary, not on a command line
    everything = "\n".join(p.text() for p in procs) + (out / "summary.json").read_text()
    for secret in (KEY.hex(), PASSPHRASE, KEY.hex().upper()):
        assert secret not in everything
        assert all(secret not in " ".join(p.argv) for p in procs)
    assert "signing on (key from" in sitl.text()


@pytest.mark.unit
def test_demo_key_file_is_private(tmp_path: Path) -> None:
    from gcs.cli.demo import write_key_file

    path = write_key_file(tmp_path, KEY)
    assert path.read_text().strip() == KEY.hex()
    assert path.stat().st_mode & 0o777 == 0o600


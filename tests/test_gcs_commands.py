"""COMMAND_LONG / COMMAND_ACK matching of the ground station's client, against a real UDP peer.

A vehicle serving two ground stations answers each with a COMMAND_ACK whose
``target_system`` names the requester (ArduPilot and PX4 both fill it); an
answer meant for the other one, or a MAV_RESULT_IN_PROGRESS, is not this
ground station's result.
"""

from __future__ import annotations

import threading
import time

import pytest
from pymavlink import mavutil

from gcs.flight.mavlink_client import GCS_SYSTEM_ID, ConnectionFailed, VehicleClient
from tests.support import deadline, free_udp_port

pytestmark = pytest.mark.unit

mavlink = mavutil.mavlink
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def _vehicle(port: int, answers: list[tuple[int, int]], stop: threading.Event) -> None:
    """A vehicle endpoint on ``port``: HEARTBEATs, and ``answers`` ((result, target_system), ...) to each command."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    next_hb = 0.0
    try:
        while not stop.is_set():
            msg = conn.recv_match(blocking=True, timeout=0.05)
            if time.monotonic() >= next_hb:
                try:
                    conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
                except OSError:
                    pass  # (no peer learned yet)
                next_hb = time.monotonic() + 0.2
            if msg is not None and msg.get_type() == "COMMAND_LONG":
                for result, target in answers:
                    conn.mav.command_ack_send(msg.command, result, 0, 0, target, 190)
    finally:
        conn.close()


def _command_with_answers(answers: list[tuple[int, int]]) -> tuple[int | None, dict]:
    port = free_udp_port()
    stop = threading.Event()
    thread = threading.Thread(target=_vehicle, args=(port, answers, stop), daemon=True)
    thread.start()
    client = VehicleClient(f"udpout:127.0.0.1:{port}")
    try:
        with deadline(20):
            client.wait_vehicle(5.0)
            try:
                result = client.command_long(ARM, (1.0,), timeout=0.3, retries=1)
            except ConnectionFailed as exc:  # "no COMMAND_ACK" is one of the outcomes under test
                assert "no COMMAND_ACK for command" in str(exc)
                result = None
        return result, dict(client.telemetry.counts)
    finally:
        stop.set()
        thread.join(2.0)
        client.close()


def test_an_ack_for_another_ground_station_is_not_ours() -> None:
    answers = [(mavlink.MAV_RESULT_DENIED, 42), (mavlink.MAV_RESULT_ACCEPTED, GCS_SYSTEM_ID)]
    result, counts = _command_with_answers(answers)
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert counts.get("ignored_ack_for_another_gcs", 0) >= 1


def test_only_acks_for_another_ground_station_mean_no_answer() -> None:
    result, counts = _command_with_answers([(mavlink.MAV_RESULT_ACCEPTED, 42)])
    assert result is None and counts["ignored_ack_for_another_gcs"] >= 2  # one per try


def test_in_progress_is_not_final_and_mavlink1_acks_still_count() -> None:
    answers = [(mavlink.MAV_RESULT_IN_PROGRESS, 0), (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0)]
    result, _ = _command_with_answers(answers)
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_the_autopilots_landed_state_is_read_and_a_bad_one_refused() -> None:
    """EXTENDED_SYS_STATE's landed state (the autopilot's land detector) is what touchdown is judged by
    (gcs.flight.link_loss.autopilot_on_ground); a value outside MAV_LANDED_STATE is counted and dropped."""
    from gcs.flight.link_loss import autopilot_on_ground

    port = free_udp_port()
    client = VehicleClient(f"udpout:127.0.0.1:{port}")
    vehicle = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        with deadline(20):
            client.send_heartbeat()
            assert vehicle.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None  # peer learned
            before = time.monotonic()
            for state in (mavlink.MAV_LANDED_STATE_IN_AIR, 7, mavlink.MAV_LANDED_STATE_ON_GROUND, 9):
                vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3)
                vehicle.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, state)
                client.pump(0.1)
                if state == mavlink.MAV_LANDED_STATE_IN_AIR:
                    assert not autopilot_on_ground(client.telemetry)
            tel = client.telemetry
            assert tel.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND  # the bad 9 did not overwrite it
            assert tel.counts.get("rejected_landed_state") == 2
            assert autopilot_on_ground(tel, since=before)
            assert not autopilot_on_ground(tel, since=time.monotonic() + 1.0)  # a report from before "since"
    finally:
        vehicle.close()
        client.close()


def test_the_ground_keeps_its_heartbeat_while_it_waits_for_an_answer() -> None:
    """A GCS HEARTBEAT per period whatever the ground station is doing (here: retrying an unanswered command),
    so that pre-flight over a lossy link never trips the autopilot's ground-station failsafe, which counts
    from the ground's last HEARTBEAT (ArduPilot FS_GCS_TIMEOUT, PX4 COM_DL_LOSS_T).  1 Hz in flight; a
    shorter period here keeps the test short."""
    from gcs.flight.mavlink_client import GCS_HEARTBEAT_INTERVAL_S

    assert GCS_HEARTBEAT_INTERVAL_S == 1.0  # as MAVLink ground stations send it
    port = free_udp_port()
    client = VehicleClient(f"udpout:127.0.0.1:{port}")
    period = client.heartbeat_interval_s = 0.2
    vehicle = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        with deadline(30):
            client.send_heartbeat()
            assert vehicle.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None  # peer learned
            vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3)
            client.pump(0.1)  # the vehicle is heard
            while vehicle.recv_match(blocking=False) is not None:
                pass
            start = time.monotonic()
            with pytest.raises(ConnectionFailed):
                client.command_long(ARM, (1.0,), timeout=0.3, retries=5)  # never answered
            waited = time.monotonic() - start
            beats = []
            while (msg := vehicle.recv_match(blocking=False)) is not None:
                if msg.get_type() == "HEARTBEAT":
                    beats.append(msg)
            assert waited >= 1.4
            # one per period of waiting, each up to one poll (50 ms) late: never a gap much longer than the period
            assert waited / (period + 0.06) - 1 <= len(beats) <= waited / period + 2, (len(beats), waited)
    finally:
        vehicle.close()
        client.close()

"""The SITL in ArduPilot flavour against pymavlink's own helpers, over UDP and TCP, and the GCS's ArduPilot set-up.

What ``tests/test_sitl.py`` already covers (wait_heartbeat, mode_mapping,
set_mode('GUIDED_NOGPS'), arducopter_arm, motors_armed_wait, param_fetch_all)
is not repeated; this file adds what pymavlink and ground stations use on top:
``flightmode`` decoding, ``motors_armed``/``motors_disarmed_wait``,
``param_set_send`` with pymavlink's parameter table, the messages clients
expect besides NED (GLOBAL_POSITION_INT, HOME_POSITION, EXTENDED_SYS_STATE),
the MAVFTP NAK that lets MAVProxy fall back to PARAM_REQUEST_LIST, a TCP
endpoint like ArduPilot's SITL on 5760 (pymavlink ``tcp:`` and ``gcs fly
--connect tcp:``), and GUID_OPTIONS handling by the ground station.
"""

from __future__ import annotations

import struct

import pytest

from tests.support import M, MavClient, deadline, free_tcp_port, run_module, running, start_sitl

pytestmark = pytest.mark.process

CMAC = (-35.363261, 149.165230, 584.0)


def test_pymavlink_helpers_modes_arming_and_parameters() -> None:
    sitl = start_sitl(autopilot="ardupilot")
    url = sitl.url
    client = MavClient(url)
    with running(sitl):
        master = client.master
        with deadline(20):
            hb = master.wait_heartbeat(timeout=5)
            assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert master.flightmode == "STABILIZE"  # pymavlink decodes the custom mode
            master.set_mode("GUIDED_NOGPS")
            assert client.heartbeat(lambda m: m.custom_mode == 20) is not None
            assert master.flightmode == "GUIDED_NOGPS"
            master.arducopter_arm()
            master.motors_armed_wait()
            assert master.motors_armed()
            master.arducopter_disarm()
            master.motors_disarmed_wait()
            assert not master.motors_armed()
            master.set_mode("LAND")
            assert client.heartbeat(lambda m: m.custom_mode == 9) is not None and master.flightmode == "LAND"
            master.arducopter_arm()
            ack = client.recv("COMMAND_ACK", cond=lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack.result == M.MAV_RESULT_FAILED  # LAND is not armable
            assert client.recv("STATUSTEXT", cond=lambda m: "not armable" in m.text) is not None
        # parameters through pymavlink's own table
        master.param_fetch_all()
        end_count = None
        with deadline(15):
            while end_count is None or len(master.params) < end_count:
                msg = client.recv("PARAM_VALUE", 2.0)
                assert msg is not None, f"parameter download stalled at {len(master.params)}"
                end_count = msg.param_count
        for name in ("GUID_OPTIONS", "GUID_TIMEOUT", "MOT_THST_HOVER", "ATC_INPUT_TC", "SIM_MASS", "SIM_ATT_KP_RLL"):
            assert name in master.params, name
        assert "COM_OF_LOSS_T" not in master.params  # PX4's names belong to the PX4 flavour
        master.param_set_send("GUID_TIMEOUT", 2.0)
        echo = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "GUID_TIMEOUT")
        assert echo.param_value == pytest.approx(2.0) and master.params["GUID_TIMEOUT"] == pytest.approx(2.0)
        master.param_fetch_one("GUID_TIMEOUT")
        assert client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "GUID_TIMEOUT").param_value == 2.0


def test_global_position_home_extended_state_and_ftp_nak() -> None:
    sitl = start_sitl(autopilot="ardupilot")
    url = sitl.url
    client = MavClient(url)
    with running(sitl):
        gpi = client.recv("GLOBAL_POSITION_INT", 5.0)
        assert gpi is not None
        assert gpi.lat == round(CMAC[0] * 1e7) and gpi.lon == round(CMAC[1] * 1e7)
        assert gpi.alt == CMAC[2] * 1000 and gpi.relative_alt == 0
        ext = client.recv("EXTENDED_SYS_STATE", 3.0)
        assert ext is not None and ext.landed_state == M.MAV_LANDED_STATE_ON_GROUND
        assert client.command(M.MAV_CMD_GET_HOME_POSITION).result == M.MAV_RESULT_ACCEPTED
        home = client.recv("HOME_POSITION", 3.0)
        assert home is not None and home.latitude == round(CMAC[0] * 1e7) and home.altitude == 584000
        assert client.command(M.MAV_CMD_REQUEST_MESSAGE, 242).result == M.MAV_RESULT_ACCEPTED
        # MAVFTP OpenFileRO "@PARAM/param.pck" (what MAVProxy asks first): a NAK at once, FileNotFound
        name = b"@PARAM/param.pck"
        request = struct.pack("<HBBBBBBI", 41, 0, 4, len(name), 0, 0, 0, 0) + name
        client.master.mav.file_transfer_protocol_send(0, 1, 1, list(request.ljust(251, b"\0")))
        reply = client.recv("FILE_TRANSFER_PROTOCOL", 3.0)
        assert reply is not None
        seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(reply.payload))
        assert (seq, opcode, size, req_opcode) == (42, 129, 1, 4)
        assert reply.payload[12] == 10  # ERR_FileNotFound
        assert reply.target_system == 255 and reply.target_component == 190


@pytest.mark.realtime
def test_tcp_endpoint_like_ardupilot_sitl_and_gcs_over_tcp(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    url = f"tcpin:127.0.0.1:{free_tcp_port()}"
    sitl = start_sitl(url=url)
    with running(sitl):
        client = MavClient(url)  # pymavlink tcp:
        with deadline(15):
            assert client.master.wait_heartbeat(timeout=5) is not None
        assert client.param("MOT_THST_HOVER") == pytest.approx(0.5)
        assert client.command(M.MAV_CMD_DO_SET_MODE, 1, 20).result == M.MAV_RESULT_ACCEPTED
        client.close()
        again = MavClient(url)  # the listener takes the next client after the first one left
        assert again.heartbeat(lambda m: m.custom_mode == 20) is not None
        pos = again.position()
        assert pos is not None and pos.z == 0.0
        assert again.command(M.MAV_CMD_DO_SET_MODE, 1, 0).result == M.MAV_RESULT_ACCEPTED
        again.close()
        out = tmp_path / "fly"
        proc = run_module(
            "gcs",
            "fly",
            "--connect",
            url.replace("tcpin:", "tcp:"),
            "--autopilot",
            "ardupilot",
            "--duration",
            "6",
            "--out",
            str(out),
            "--quiet",
        )
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "bounded" in proc.stdout
    assert sitl.returncode == 0, sitl.text()


@pytest.mark.realtime
def test_gcs_sets_guid_options_or_refuses(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    sitl = start_sitl(autopilot="ardupilot")
    url = sitl.url  # GUID_OPTIONS = 0: thrust would mean a climb rate
    connect = url.replace("udpin:", "udpout:")
    with running(sitl):
        refused = run_module(
            "gcs",
            "fly",
            "--connect",
            connect,
            "--autopilot",
            "ardupilot",
            "--no-set-thrust-option",
            "--duration",
            "3",
            "--out",
            str(tmp_path / "refused"),
            "--quiet",
        )
        assert refused.returncode == 1
        assert "GUID_OPTIONS=0: thrust would mean a climb rate" in refused.stderr
        client = MavClient(url)
        assert client.param("GUID_OPTIONS") == 0  # untouched
        wrong = run_module(
            "gcs",
            "fly",
            "--connect",
            connect,
            "--autopilot",
            "px4",
            "--duration",
            "3",
            "--out",
            str(tmp_path / "wrong"),
            "--quiet",
        )
        assert wrong.returncode == 1 and "HEARTBEAT says autopilot 3" in wrong.stderr
        flown = run_module("gcs", "fly", "--connect", connect, "--duration", "3", "--out", str(tmp_path / "set"))
        assert flown.returncode == 0, flown.stdout + flown.stderr
        assert "set GUID_OPTIONS 0 -> 8 (thrust as thrust)" in flown.stderr
        assert "autopilot ardupilot" in flown.stderr  # auto-detected from HEARTBEAT autopilot 3
        client.master.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        client.pump(1.0)  # what arrived meanwhile
        assert client.param("GUID_OPTIONS") == 8  # read back from the vehicle itself
        client.close()

"""MAVLink FTP (FILE_TRANSFER_PROTOCOL): the vehicle has no file system and says so at once.

MAVProxy fetches parameters with MAVFTP first (``@PARAM/param.pck``) and
falls back to PARAM_REQUEST_LIST when the transfer fails; QGroundControl and
MAVSDK probe FTP too.  Ignoring the requests would make each client wait
through its retries (MAVProxy: ten), so every request is answered with a
NAK the way ArduPilot's ``GCS_FTP`` answers an unknown path: reply sequence
= request sequence + 1, opcode Nack (129), req_opcode = the request's,
size 1, data[0] = the error.  TerminateSession and ResetSessions are ACKed.

Payload layout (mavlink.io FTP): seq uint16, session uint8, opcode uint8,
size uint8, req_opcode uint8, burst_complete uint8, padding uint8,
offset uint32, data[239].
"""

from __future__ import annotations

import struct

PAYLOAD_LEN = 251
HEADER = struct.Struct("<HBBBBBBI")
OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_ACK = 128
OP_NACK = 129
ERR_FAIL = 1
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_NOT_FOUND = 10
#: Opcodes that name a path (ListDirectory, OpenFileRO, CreateFile, RemoveFile, CreateDirectory,
#: RemoveDirectory, OpenFileWO, TruncateFile, Rename, CalcFileCRC32, ListDirectoryWithTime).
PATH_OPCODES = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14, 16})


def reply(payload: bytes | bytearray | list[int]) -> bytes | None:
    """The reply payload (251 bytes) to one request payload, or None if it is not a request."""
    data = bytes(payload)
    if len(data) < HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, _offset = HEADER.unpack_from(data)
    if opcode >= OP_ACK:  # a reply, not a request
        return None
    if opcode in (OP_TERMINATE_SESSION, OP_RESET_SESSIONS):
        out = HEADER.pack((seq + 1) & 0xFFFF, session, OP_ACK, 0, opcode, 0, 0, 0)
    else:
        error = ERR_FILE_NOT_FOUND if opcode in PATH_OPCODES else ERR_UNKNOWN_COMMAND
        out = HEADER.pack((seq + 1) & 0xFFFF, session, OP_NACK, 1, opcode, 0, 0, 0) + bytes([error])
    return out.ljust(PAYLOAD_LEN, b"\0")

"""A TCP listening endpoint for the SITL (``--mavlink tcpin:HOST:PORT``), like ArduPilot's SITL on 5760.

pymavlink's ``mavtcpin`` accepts one client but never notices when that
client goes away (a closed socket reads as empty forever) and writes with a
plain non-blocking ``send`` that may cut a frame short.  This subclass keeps
pymavlink's framing and fixes both:

* ``recv`` accepts a waiting client, reads whatever bytes are there (a byte
  stream: frames may span reads, the parser keeps the partial tail), and on
  end-of-file or a socket error drops the client and listens again;
* ``write`` sends whole frames (``sendall`` with a short timeout; a client
  that does not read for that long is dropped).

``fd`` always names the socket worth waiting on (the client, else the
listening socket), so ``select`` on it wakes the server for both.
"""

from __future__ import annotations

import select
import socket
from typing import Any

from pymavlink import mavutil

#: Longest a telemetry write may block on a slow client before it is dropped [s].
SEND_TIMEOUT_S = 0.05
#: Bytes read per call.
RECV_SIZE = 65536


class TcpServerConnection(mavutil.mavtcpin):
    """``mavtcpin`` with client hand-over, EOF detection and whole-frame writes."""

    #: The server must not drop a partial frame at the end of a read (it is a stream).
    is_stream = True

    def __init__(self, device: str, source_system: int = 1, source_component: int = 1) -> None:
        super().__init__(device, source_system=source_system, source_component=source_component)
        self.clients_served = 0

    def _drop_client(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except OSError:
                pass
        self.port = None
        self.fd = self.listen.fileno()

    def _accept(self) -> None:
        try:
            port, _ = self.listen.accept()
        except OSError:
            return
        port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        port.settimeout(SEND_TIMEOUT_S)
        mavutil.set_close_on_exec(port.fileno())
        self.port = port
        self.fd = port.fileno()
        self.clients_served += 1

    def recv(self, n: int | None = None) -> bytes:  # noqa: ARG002 - pymavlink's signature
        """Bytes waiting from the client (b"" if none); accepts a new client first."""
        if self.port is None:
            self._accept()
            if self.port is None:
                return b""
        try:
            readable, _, _ = select.select([self.port], [], [], 0)
            if not readable:
                return b""
            data = self.port.recv(RECV_SIZE)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return b""
        except (OSError, ValueError):
            self._drop_client()
            return b""
        if not data:  # end of file: the client closed
            self._drop_client()
        return data

    def write(self, buf: Any) -> None:
        """Send one whole frame to the client, if there is one."""
        if self.port is None:
            return
        try:
            self.port.sendall(bytes(buf))
        except OSError:
            self._drop_client()

    def close(self) -> None:
        """Close the client and the listening socket."""
        self._drop_client()
        self.listen.close()

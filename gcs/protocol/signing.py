"""MAVLink 2 message signing for the ground station (pymavlink's signing, hardened).

The same key conventions and checks as the vehicle's (``sitl_vehicle/signing.py``;
``gcs`` must not import ``sitl_vehicle``, hence the twin module).

Key material (``--signing-key-file FILE`` or the ``MAVLINK_SIGNING_KEY``
environment variable): 64 hexadecimal digits are the 32-byte key itself;
anything else is a passphrase hashed with SHA-256, as MAVProxy's
``signing setup PASSPHRASE`` does.  The key is never printed.

With a key the ground station signs everything it sends and accepts, unsigned,
only RADIO_STATUS (a radio modem's own report): a vehicle that signs sends
signed HEARTBEATs, and an unsigned HEARTBEAT claiming "disarmed" must not end
a flight.  Every other message must carry a valid signature with a timestamp
newer than the last one of its stream (link id, system, component).  Replays
and new streams more than a minute behind our clock are refused.

pymavlink's own ``MAVLink.check_signature`` records a stream's timestamp
*before* it verifies the signature, so one forged frame with a far-future
timestamp would lock the real ground station out, and forged frames with
random stream ids grow its table without bound.  :func:`install` therefore
replaces it on the connection with a check that verifies the signature
first, and records why each frame was refused.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: Environment variable holding the key (hex or passphrase), the alternative to a key file.
ENV_VAR = "MAVLINK_SIGNING_KEY"
#: Messages that may arrive unsigned when signing is on (RADIO_STATUS).
UNSIGNED_ALLOWED = frozenset({109})
#: A new stream may start at most this far behind our timestamp [10 us units] (one minute, as pymavlink).
NEW_STREAM_WINDOW = 6000 * 1000
#: Streams remembered at most (valid signatures only, so only key holders can add any).
MAX_STREAMS = 1024

_SIGN_TS = struct.Struct("<IH")


class SigningKeyError(ValueError):
    """The key file or variable is missing, unreadable or empty (one-line message)."""


def key_from_text(text: str) -> bytes:
    """32-byte key from 64 hex digits, else the SHA-256 of the passphrase (MAVProxy's convention)."""
    text = text.strip()
    if not text:
        raise SigningKeyError("the signing key is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def load_key(path: str | None, environ: dict[str, str] | None = None) -> tuple[bytes | None, str | None]:
    """The signing key from ``path`` (wins) or :data:`ENV_VAR`; (None, None) without either.

    Returns
    -------
    (key, source)
        ``source`` names where the key came from (the file path or the
        variable name), never the key.  A file readable by group or others
        is used; :func:`key_file_warning` reports it.

    Raises
    ------
    SigningKeyError
        Unreadable or empty file, empty variable.
    """
    env = os.environ if environ is None else environ
    if path:
        try:
            text = Path(path).read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            raise SigningKeyError(f"cannot read --signing-key-file {path}: {exc.strerror or exc}") from None
        try:
            return key_from_text(text), path
        except SigningKeyError:
            raise SigningKeyError(f"--signing-key-file {path} is empty") from None
    value = env.get(ENV_VAR)
    if value is None:
        return None, None
    try:
        return key_from_text(value), ENV_VAR
    except SigningKeyError:
        raise SigningKeyError(f"{ENV_VAR} is set but empty") from None


def key_file_warning(path: str | None) -> str | None:
    """A warning if the key file can be read by group or others (like ssh), else None."""
    if not path:
        return None
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        return f"signing key file {path} is accessible by others (mode {stat.S_IMODE(mode):o}); chmod 600 it"
    return None


class SigningGuard:
    """Signature verification with the reasons for each refusal counted.

    Attributes
    ----------
    counters : Counter
        ``signing_unsigned`` (unsigned message not in the allowed list),
        ``signing_bad_signature``, ``signing_replay`` (timestamp not newer
        than the stream's last), ``signing_stale`` (new stream too old),
        ``signing_unsigned_allowed``, ``signing_ok``.
    last_reason : str or None
        Why the most recent frame was refused (for the rate-limited report).
    """

    def __init__(self, key: bytes, counters: Counter[str] | None = None,
                 allowed_unsigned: frozenset[int] = UNSIGNED_ALLOWED) -> None:
        self.key = key
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.allowed_unsigned = allowed_unsigned
        self.last_reason: str | None = None
        self.mav: Any = None
        self._failed_check = False

    def allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        """pymavlink's ``allow_unsigned_callback``: only the messages in ``allowed_unsigned``.

        pymavlink also calls it after a failed signature check; that frame is
        counted under the check's reason, not as unsigned.
        """
        failed_check, self._failed_check = self._failed_check, False
        if msg_id in self.allowed_unsigned:
            self.counters["signing_unsigned_allowed"] += 1
            return True
        if not failed_check:
            self.counters["signing_unsigned"] += 1
            self.last_reason = f"unsigned message id {msg_id}"
        return False

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Verify the signature first, then the stream timestamp (replacement for pymavlink's)."""
        signing = self.mav.signing
        self._failed_check = True
        h = hashlib.sha256()
        h.update(self.key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            self.counters["signing_bad_signature"] += 1
            self.last_reason = "bad signature"
            return False
        tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                self.counters["signing_replay"] += 1
                self.last_reason = "replayed (old timestamp)"
                return False
        elif timestamp + NEW_STREAM_WINDOW < signing.timestamp:
            self.counters["signing_stale"] += 1
            self.last_reason = "new stream with a stale timestamp"
            return False
        if last is None and len(signing.stream_timestamps) >= MAX_STREAMS:
            oldest = min(signing.stream_timestamps, key=signing.stream_timestamps.__getitem__)
            del signing.stream_timestamps[oldest]
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        self.counters["signing_ok"] += 1
        self._failed_check = False
        return True


def install(conn: Any, key: bytes, counters: Counter[str] | None = None,
            allowed_unsigned: frozenset[int] = UNSIGNED_ALLOWED) -> SigningGuard:
    """Turn on signing on a pymavlink connection (sign outgoing, verify incoming).

    Returns the :class:`SigningGuard` whose counters say why frames were refused.
    """
    guard = SigningGuard(key, counters, allowed_unsigned)
    callback: Callable[[Any, int], bool] = guard.allow_unsigned
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=callback)
    guard.mav = conn.mav
    conn.mav.check_signature = guard.check_signature  # the instance attribute wins over the method
    return guard

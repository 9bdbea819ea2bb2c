"""MAVLink 2 message signing for the simulated vehicle.

The key conventions, the hardened signature check and the counters are the
ground station's (:mod:`gcs.protocol.signing`; the ground station must not import
``sitl_vehicle``, the vehicle may use the ground station's module).  The one
difference is the vehicle's policy: with a key it accepts, unsigned, only
HEARTBEAT and RADIO_STATUS (as PX4 does); every other message must carry a
valid signature with a timestamp newer than the last one of its stream, and
replays are refused.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from gcs.protocol import signing as _gcs_signing
from gcs.protocol.signing import SigningGuard, SigningKeyError, key_file_warning, key_from_text, load_key

#: Messages that may arrive unsigned when signing is on (PX4's list: HEARTBEAT, RADIO_STATUS).
UNSIGNED_ALLOWED = frozenset({0, 109})

__all__ = [
    "UNSIGNED_ALLOWED",
    "SigningGuard",
    "SigningKeyError",
    "install",
    "key_file_warning",
    "key_from_text",
    "load_key",
]


def install(conn: Any, key: bytes, counters: Counter[str] | None = None,
            allowed_unsigned: frozenset[int] = UNSIGNED_ALLOWED) -> SigningGuard:
    """Turn on signing on the vehicle's connection with the vehicle's unsigned-message policy."""
    return _gcs_signing.install(conn, key, counters, allowed_unsigned)

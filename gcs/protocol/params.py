"""How a parameter's value travels in PARAM_VALUE / PARAM_SET's float field, per ``param_type``.

MAVLink carries every parameter value in a 32-bit float field.  Two
encodings exist for integer-typed parameters:

* **C cast** (ArduPilot): the integer's value converted to float
  (``(float)int_value``); exact up to 2**24.
* **bytewise** (PX4, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): the
  integer's four little-endian bytes reinterpreted as a float.  INT32 1 is
  then the denormal 1.4e-45, not 1.0 -- reading it as a float gives 0, and a
  PARAM_SET of 4.0 tagged INT32 sets 1082130432.

PX4's ``mavlink_parameters.cpp`` sends and expects bytewise values for
``MAV_PARAM_TYPE_INT32`` (its integer parameters); ArduPilot's
``GCS_Param.cpp`` casts.  The ground station and the emulated vehicle both use
these two functions.
"""

from __future__ import annotations

import struct

#: MAV_PARAM_TYPE (common.xml)
MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

_BYTEWISE_FORMATS = {
    MAV_PARAM_TYPE_UINT8: "<B3x",
    MAV_PARAM_TYPE_INT8: "<b3x",
    MAV_PARAM_TYPE_UINT16: "<H2x",
    MAV_PARAM_TYPE_INT16: "<h2x",
    MAV_PARAM_TYPE_UINT32: "<I",
    MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float, param_type: int, bytewise: bool) -> float:
    """The float to put in PARAM_SET / PARAM_VALUE's ``param_value`` for ``value``.

    Parameters
    ----------
    value : float
        The parameter's value (an integer for the integer types).
    param_type : int
        MAV_PARAM_TYPE.
    bytewise : bool
        True for PX4's bytewise encoding of the integer types, False for the C cast.

    Raises
    ------
    ValueError
        An integer type given a value that does not fit it (or is not whole).
    """
    fmt = _BYTEWISE_FORMATS.get(param_type)
    if fmt is None:
        return float(value)
    if value != int(value):
        raise ValueError(f"parameter of integer type {param_type} given a fractional value {value!r}")
    if not bytewise:
        return float(int(value))
    try:
        raw = struct.pack(fmt, int(value))
    except struct.error:
        raise ValueError(f"value {value!r} does not fit MAV_PARAM_TYPE {param_type}") from None
    return struct.unpack("<f", raw.ljust(4, b"\0"))[0]


def decode_param_value(wire: float, param_type: int, bytewise: bool) -> float:
    """The parameter's value from PARAM_VALUE / PARAM_SET's ``param_value`` (inverse of :func:`encode_param_value`)."""
    fmt = _BYTEWISE_FORMATS.get(param_type)
    if fmt is None:
        return float(wire)
    if not bytewise:
        return float(round(wire)) if wire == wire else wire
    raw = struct.pack("<f", wire)
    return float(struct.unpack(fmt, raw)[0])

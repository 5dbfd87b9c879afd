"""Messages PX4 speaks that pymavlink's generated common dialect lacks, as pymavlink message
classes registered in its map, so the same codec packs, signs and decodes them.

PROTOCOL_VERSION (300, minimal.xml, CRC extra 217): the answer to
MAV_CMD_REQUEST_PROTOCOL_VERSION, which QGroundControl sends first on every new link.

SET_ATTITUDE_TARGET's ``thrust_body`` extension (common.xml; pymavlink's dialect ends the
message at ``thrust``): read from the frame as it arrived (``set_attitude_thrust_body``).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as M

MAVLINK_MSG_ID_PROTOCOL_VERSION = 300


class MAVLink_protocol_version_message(M.MAVLink_message):  # noqa: N801 (pymavlink's naming)
    """PROTOCOL_VERSION: the MAVLink version in use (100 x major), the lowest and highest the
    sender speaks, and the hashes of the spec and library it was built from."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash",
                  "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int,
                 spec_version_hash: Sequence[int], library_version_hash: Sequence[int]) -> None:
        M.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.version, self.min_version, self.max_version,
                                     *self.spec_version_hash[:8], *self.library_version_hash[:8])
        return bytes(self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1))


M.mavlink_map.setdefault(MAVLINK_MSG_ID_PROTOCOL_VERSION, MAVLink_protocol_version_message)


#: SET_ATTITUDE_TARGET's base payload: time_boot_ms, q, three rates, thrust (4 + 16 + 12 + 4),
#: target system and component, type_mask; thrust_body (3 floats) follows as its extension
_SET_ATTITUDE_BASE_BYTES = 39
_THRUST_BODY = struct.Struct("<3f")


def set_attitude_thrust_body(msg: Any) -> tuple[float, float, float]:
    """The thrust_body extension of a received SET_ATTITUDE_TARGET (body FRD, normalized),
    from its MAVLink 2 frame; zeros where the sender left it out (MAVLink 2 drops trailing
    zero bytes; a MAVLink 1 frame has no extensions)."""
    buf = bytes(msg.get_msgbuf())
    if len(buf) < 10 or buf[0] != 0xFD:
        return (0.0, 0.0, 0.0)
    payload = buf[10:10 + buf[1]]
    ext = payload[_SET_ATTITUDE_BASE_BYTES:_SET_ATTITUDE_BASE_BYTES + _THRUST_BODY.size]
    x, y, z = _THRUST_BODY.unpack(ext.ljust(_THRUST_BODY.size, b"\0"))
    return (x, y, z)

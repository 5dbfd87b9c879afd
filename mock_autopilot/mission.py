"""PX4's mission protocol, as the mock serves it: the mission, fence and rally lists, their
upload, download and clear (MAVLink mission microservice). Pure: handlers feed it messages and
send what it returns.

The three lists (MAV_MISSION_TYPE 0 mission, 1 fence, 2 rally) hold MISSION_ITEM_INT fields.
Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each item in turn -> MISSION_ITEM_INT (or the
float MISSION_ITEM) -> MISSION_ACK; the list is replaced only when the whole upload arrived
(PX4 keeps the old one until then). A new MISSION_COUNT restarts an upload; an item out of
sequence is requested again. Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then
MISSION_ITEM_INT (or MISSION_ITEM) for each MISSION_REQUEST_INT (or MISSION_REQUEST).
MISSION_CLEAR_ALL empties a list. Replies are addressed to the client that asked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as M

MISSION, FENCE, RALLY = 0, 1, 2
MISSION_TYPES = (MISSION, FENCE, RALLY)
MAX_ITEMS = 500  #: PX4's dataman holds a few hundred items per list on SITL


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT, its position as PX4 stores it (x, y in degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass(slots=True)
class _Upload:
    mission_type: int
    count: int
    client: tuple[int, int]
    items: list[MissionItem]


class MissionStore:
    """The three lists and the transfers in progress."""

    def __init__(self, validators: dict[int, Callable[[list[MissionItem]], int | None]]
                 | None = None) -> None:
        #: per list type, a check of a whole upload: a MAV_MISSION result refusing it, or None
        self.validators = dict(validators or {})
        self.lists: dict[int, list[MissionItem]] = {t: [] for t in MISSION_TYPES}
        self.current = 0  #: the mission item being flown (MISSION_CURRENT.seq)
        self.version = 0  #: bumped when a list changes
        self._upload: _Upload | None = None

    @property
    def mission(self) -> list[MissionItem]:
        return self.lists[MISSION]

    def handle(self, msg: Any) -> list[Any]:
        """One mission-protocol message in; the replies out (empty for a foreign one)."""
        kind = msg.get_type()
        client = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = int(getattr(msg, "mission_type", MISSION))
        if mtype not in MISSION_TYPES:
            return [self._ack(client, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if kind == "MISSION_COUNT":
            return self._count(client, int(msg.count), mtype)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._item(client, msg, kind == "MISSION_ITEM_INT")
        if kind == "MISSION_REQUEST_LIST":
            return [M.MAVLink_mission_count_message(client[0], client[1],
                                                    len(self.lists[mtype]), mtype)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = self.lists[mtype]
            seq = int(msg.seq)
            if not 0 <= seq < len(items):
                return [self._ack(client, M.MAV_MISSION_INVALID_SEQUENCE, mtype)]
            return [self._item_message(client, items[seq], mtype,
                                       as_int=kind == "MISSION_REQUEST_INT")]
        if kind == "MISSION_CLEAR_ALL":
            self.lists[mtype] = []
            if mtype == MISSION:
                self.current = 0
            self.version += 1
            return [self._ack(client, M.MAV_MISSION_ACCEPTED, mtype)]
        if kind == "MISSION_SET_CURRENT":
            seq = int(msg.seq)
            if not 0 <= seq < len(self.mission):
                return [self._ack(client, M.MAV_MISSION_INVALID_SEQUENCE, MISSION)]
            self.current = seq
            return []
        return []  # MISSION_ACK from a client ends its download: nothing to say

    # -- upload -------------------------------------------------------------------------------

    def _count(self, client: tuple[int, int], count: int, mtype: int) -> list[Any]:
        if count < 0 or count > MAX_ITEMS:
            return [self._ack(client, M.MAV_MISSION_NO_SPACE, mtype)]
        if count == 0:  # an empty upload clears the list
            self._upload = None
            self.lists[mtype] = []
            self.version += 1
            return [self._ack(client, M.MAV_MISSION_ACCEPTED, mtype)]
        self._upload = _Upload(mtype, count, client, [])
        return [self._request(client, 0, mtype)]

    def _item(self, client: tuple[int, int], msg: Any, is_int: bool) -> list[Any]:
        up = self._upload
        if up is None or client != up.client or int(getattr(msg, "mission_type", 0)) != \
                up.mission_type:
            return [self._ack(client, M.MAV_MISSION_DENIED, int(getattr(msg, "mission_type",
                                                                         0)))]
        seq = int(msg.seq)
        expected = len(up.items)
        if seq != expected:  # out of sequence: ask for the one we want again
            return [self._request(client, expected, up.mission_type)]
        params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:
            if int(msg.frame) != M.MAV_FRAME_MISSION and not _finite(msg.x, msg.y):
                return [self._ack(client, M.MAV_MISSION_INVALID, up.mission_type)]
            global_frame = int(msg.frame) not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_MISSION)
            scale = 1e7 if global_frame else 1e4  # PX4 keeps local x, y in 1e-4 m
            x, y = (int(round(float(v) * scale)) if _finite(float(v)) else 0
                    for v in (msg.x, msg.y))
        if int(msg.frame) != M.MAV_FRAME_MISSION and not _finite(float(msg.z)):
            # a position needs its altitude; MAV_FRAME_MISSION items (DO_CHANGE_SPEED, ...)
            # carry plain parameters, NaN for unused
            return [self._ack(client, M.MAV_MISSION_INVALID_PARAM7, up.mission_type)]
        up.items.append(MissionItem(seq, int(msg.frame), int(msg.command), int(msg.current),
                                    int(msg.autocontinue), params, x, y, float(msg.z)))
        if len(up.items) < up.count:
            return [self._request(client, len(up.items), up.mission_type)]
        check = self.validators.get(up.mission_type)
        refusal = check(up.items) if check is not None else None
        if refusal is not None:  # the old list stays, as PX4 keeps it on a failed upload
            self._upload = None
            return [self._ack(client, refusal, up.mission_type)]
        self.lists[up.mission_type] = up.items
        if up.mission_type == MISSION:
            self.current = 0
        self.version += 1
        self._upload = None
        return [self._ack(client, M.MAV_MISSION_ACCEPTED, up.mission_type)]

    # -- messages -----------------------------------------------------------------------------

    def _request(self, client: tuple[int, int], seq: int, mtype: int) -> Any:
        return M.MAVLink_mission_request_int_message(client[0], client[1], seq, mtype)

    @staticmethod
    def _ack(client: tuple[int, int], result: int, mtype: int) -> Any:
        return M.MAVLink_mission_ack_message(client[0], client[1], result, mtype)

    @staticmethod
    def _item_message(client: tuple[int, int], it: MissionItem, mtype: int,
                      as_int: bool) -> Any:
        if as_int:
            return M.MAVLink_mission_item_int_message(
                client[0], client[1], it.seq, it.frame, it.command, it.current,
                it.autocontinue, *it.params, it.x, it.y, it.z, mtype)
        global_frame = it.frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_MISSION)
        scale = 1e-7 if global_frame else 1e-4
        return M.MAVLink_mission_item_message(
            client[0], client[1], it.seq, it.frame, it.command, it.current, it.autocontinue,
            *it.params, it.x * scale, it.y * scale, it.z, mtype)

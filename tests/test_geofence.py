"""The geofence's geometry and rules (mock_autopilot.geofence), on their own: polygons and
circles, inclusion and exclusion as PX4 combines them, the distance limits, bad fence items and
the uploads PX4 refuses."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as M

from mock_autopilot.geofence import Geofence, Zone, fence_from_items, fence_upload_result
from mock_autopilot.mission import MissionItem

SQUARE = ((0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0))  # north, east [m]


def test_a_point_is_in_a_polygon_or_circle_where_it_lies() -> None:
    square = Zone(True, vertices_ne_m=SQUARE)
    assert square.contains(5.0, 5.0) and square.contains(9.9, 0.1)
    assert not square.contains(10.5, 5.0) and not square.contains(5.0, -0.1)
    notch = Zone(True, vertices_ne_m=((0, 0), (10, 0), (10, 10), (5, 5), (0, 10)))  # concave
    assert notch.contains(2.0, 5.0) and not notch.contains(5.0, 7.0)
    circle = Zone(False, centre_ne_m=(3.0, 4.0), radius_m=2.0)
    assert circle.contains(4.9, 4.0) and not circle.contains(5.1, 4.0)


def test_inside_one_inclusion_and_outside_every_exclusion() -> None:
    fence = Geofence((Zone(True, vertices_ne_m=SQUARE),
                      Zone(True, centre_ne_m=(20.0, 0.0), radius_m=3.0),
                      Zone(False, centre_ne_m=(5.0, 5.0), radius_m=1.0)))
    home = (0.0, 0.0, 0.0)
    assert fence.breach((2.0, 2.0, -3.0), home, 0.0, 0.0) is None
    assert fence.breach((21.0, 0.0, -3.0), home, 0.0, 0.0) is None  # in the other inclusion
    assert fence.breach((15.0, 0.0, -3.0), home, 0.0, 0.0) == "outside the fence"
    assert fence.breach((5.5, 5.0, -3.0), home, 0.0, 0.0) == "inside an exclusion zone"
    assert Geofence().breach((500.0, 0.0, -3.0), home, 0.0, 0.0) is None  # no fence, no limits
    assert "GF_MAX_HOR_DIST" in Geofence().breach((30.0, 40.0, -3.0), home, 49.0, 0.0)
    assert Geofence().breach((30.0, 40.0, -3.0), home, 51.0, 0.0) is None
    assert "GF_MAX_VER_DIST" in Geofence().breach((0.0, 0.0, -12.0), home, 0.0, 10.0)


def item(seq: int, command: int, north: float, east: float, param1: float) -> MissionItem:
    return MissionItem(seq, M.MAV_FRAME_GLOBAL_INT, command, 0, 1, (param1, 0.0, 0.0, 0.0),
                       int(north * 1e7), int(east * 1e7), 0.0)


def test_fence_items_become_zones_and_bad_ones_are_named() -> None:
    def local(lat: float, lon: float) -> np.ndarray:  # degE7 of the test stand for metres
        return np.array([lat, lon, 0.0])
    poly = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    items = [item(k, poly, n, e, 4) for k, (n, e) in enumerate(SQUARE)]
    items.append(item(4, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 5.0, 5.0, 1.0))
    items.append(item(5, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0.0, 0.0, -2.0))  # bad radius
    items += [item(6, poly, 0, 0, 2), item(7, poly, 1, 1, 2)]  # two vertices: no polygon
    items.append(item(8, M.MAV_CMD_NAV_WAYPOINT, 0, 0, 0))
    fence, problems = fence_from_items(items, local)
    assert len(fence.zones) == 2
    assert fence.zones[0].vertices_ne_m == SQUARE and fence.zones[0].inclusion
    assert fence.zones[1].radius_m == 1.0 and not fence.zones[1].inclusion
    assert [p.split(":")[0] for p in problems] == ["fence item 5", "fence item 6",
                                                   "fence item 7", "fence item 8"]


def test_a_fence_upload_is_refused_as_px4_refuses_it() -> None:
    poly = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    square = [item(k, poly, n, e, 4) for k, (n, e) in enumerate(SQUARE)]
    ret = item(4, M.MAV_CMD_NAV_FENCE_RETURN_POINT, 1.0, 1.0, 0.0)
    assert fence_upload_result(square + [ret]) is None
    assert fence_upload_result(square[:2]) == M.MAV_MISSION_ERROR  # cut short
    assert fence_upload_result([item(0, poly, 0, 0, 2), item(1, poly, 1, 1, 2)]) == \
        M.MAV_MISSION_ERROR  # fewer than 3 vertices
    local = MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0, 1,
                        (10.0, 0.0, 0.0, 0.0), 0, 0, 0.0)
    assert fence_upload_result([local]) == M.MAV_MISSION_UNSUPPORTED_FRAME
    fence, problems = fence_from_items(square + [ret], lambda lat, lon: np.array([lat, lon, 0.0]))
    assert len(fence.zones) == 1 and problems == []  # the return point is no zone, no problem

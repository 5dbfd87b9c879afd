"""PX4's geofence, as the mock enforces it: the uploaded fence (polygons and circles, inclusion
and exclusion) and the GF_MAX_HOR_DIST / GF_MAX_VER_DIST limits around home. Pure: the handlers
build a Geofence from the fence list, the vehicle asks whether a position breaks it.

As PX4's Geofence::isInsidePolygonOrCircle: a position is inside when it is inside at least one
inclusion zone (if there is any) and outside every exclusion zone. Positions are local NED [m]
from the home origin (the fence's latitudes and longitudes projected as the telemetry does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as M

from mock_autopilot.mission import MissionItem

POLYGON_INCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
POLYGON_EXCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
CIRCLE_INCLUSION = M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
CIRCLE_EXCLUSION = M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004


@dataclass(frozen=True, slots=True)
class Zone:
    """A polygon (vertices north, east [m]) or a circle (centre and radius [m])."""

    inclusion: bool
    vertices_ne_m: tuple[tuple[float, float], ...] = ()
    centre_ne_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0

    def contains(self, north_m: float, east_m: float) -> bool:
        if not self.vertices_ne_m:
            return math.hypot(north_m - self.centre_ne_m[0],
                              east_m - self.centre_ne_m[1]) <= self.radius_m
        inside = False  # even-odd ray casting along +east
        v = self.vertices_ne_m
        for (n1, e1), (n2, e2) in zip(v, v[1:] + v[:1]):
            if (n1 > north_m) != (n2 > north_m):
                e_cross = e1 + (north_m - n1) * (e2 - e1) / (n2 - n1)
                if east_m < e_cross:
                    inside = not inside
        return inside


@dataclass(frozen=True, slots=True)
class Geofence:
    """The uploaded zones; the distance limits come from the parameters at each check."""

    zones: tuple[Zone, ...] = ()

    def breach(self, pos_ned_m: Sequence[float], home_ned_m: Sequence[float],
               max_hor_m: float, max_ver_m: float) -> str | None:
        """What the position breaks (a short text), or None."""
        north, east, down = (float(v) for v in pos_ned_m)
        if max_hor_m > 0.0 and math.hypot(north - home_ned_m[0],
                                          east - home_ned_m[1]) > max_hor_m:
            return f"more than GF_MAX_HOR_DIST {max_hor_m:g} m from home"
        if max_ver_m > 0.0 and float(home_ned_m[2]) - down > max_ver_m:
            return f"more than GF_MAX_VER_DIST {max_ver_m:g} m above home"
        inclusions = [z for z in self.zones if z.inclusion]
        if inclusions and not any(z.contains(north, east) for z in inclusions):
            return "outside the fence"
        if any(z.contains(north, east) for z in self.zones if not z.inclusion):
            return "inside an exclusion zone"
        return None


GLOBAL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
RETURN_POINT = M.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000: stored, not a zone


def fence_upload_result(items: Sequence[MissionItem]) -> int | None:
    """PX4's refusals of a fence upload (MavlinkMissionManager): an item in a frame without
    latitude and longitude (MAV_MISSION_UNSUPPORTED_FRAME), a polygon of fewer than 3
    vertices or one cut short (MAV_MISSION_ERROR); None accepts it."""
    k = 0
    while k < len(items):
        it = items[k]
        if it.frame not in GLOBAL_FRAMES:
            return int(M.MAV_MISSION_UNSUPPORTED_FRAME)
        if it.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            count = int(it.params[0]) if math.isfinite(it.params[0]) else 0
            group = items[k:k + count]
            if count < 3 or len(group) < count or any(g.command != it.command for g in group):
                return int(M.MAV_MISSION_ERROR)
            k += count
        else:
            k += 1
    return None


def fence_from_items(items: Sequence[MissionItem],
                     local: Callable[[float, float], np.ndarray]) -> tuple[Geofence, list[str]]:
    """The Geofence of a fence list (MAV_MISSION_TYPE_FENCE), with a text for each item it
    could not use. ``local(lat_deg, lon_deg)`` gives north, east [m] from the home origin.
    A polygon is vertex_count (param1) consecutive vertices of one kind; a circle is one item
    with its radius in param1."""
    zones: list[Zone] = []
    problems: list[str] = []
    k = 0
    while k < len(items):
        it = items[k]
        if it.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
            n, e = (float(v) for v in local(it.lat_deg, it.lon_deg)[:2])
            radius = it.params[0]
            if math.isfinite(radius) and radius > 0.0:
                zones.append(Zone(it.command == CIRCLE_INCLUSION, centre_ne_m=(n, e),
                                  radius_m=float(radius)))
            else:
                problems.append(f"fence item {it.seq}: circle radius {radius!r}")
            k += 1
        elif it.command in (POLYGON_INCLUSION, POLYGON_EXCLUSION):
            count = int(it.params[0]) if math.isfinite(it.params[0]) else 0
            group = items[k:k + count]
            if count < 3 or len(group) < count or any(
                    g.command != it.command for g in group):
                problems.append(f"fence item {it.seq}: a polygon of {count} vertices")
                k += 1
                continue
            vertices = tuple(tuple(float(v) for v in local(g.lat_deg, g.lon_deg)[:2])
                             for g in group)
            zones.append(Zone(it.command == POLYGON_INCLUSION,
                              vertices_ne_m=vertices))  # type: ignore[arg-type]
            k += count
        elif it.command == RETURN_POINT:
            k += 1
        else:
            problems.append(f"fence item {it.seq}: command {it.command} is not a fence item")
            k += 1
    return Geofence(tuple(zones)), problems

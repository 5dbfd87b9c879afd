"""mavio: MAVLink transport for asyncio on pymavlink's codec, and PX4 mode helpers.

Shared by the offboard app and the mock autopilot; imports nothing of the project.
"""

from mavio.endpoint import Endpoint, EndpointStats, LinkUrl, open_endpoint, parse_url
from mavio.px4 import Px4Mode, decode_px4_mode, px4_custom_mode
from mavio.tlog import TlogWriter

__all__ = ["Endpoint", "EndpointStats", "LinkUrl", "Px4Mode", "TlogWriter", "decode_px4_mode",
           "open_endpoint", "parse_url", "px4_custom_mode"]

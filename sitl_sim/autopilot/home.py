"""MAV_CMD_DO_SET_HOME: moving the vehicle's home, as PX4's commander does.

``HomeCommands`` is mixed into ``sitl_sim.autopilot.Autopilot``; its handler is in the
command handlers' table and answers both COMMAND_LONG and COMMAND_INT (degE7).

Notes
-----
MAVLink contract implemented here (PX4 v1.14 commander):

- param1 >= 0.5: home is where the vehicle is now. Otherwise param5/6/7 latitude,
  longitude deg and altitude m AMSL, all three finite, else DENIED (param4, the yaw,
  is not kept: HOME_POSITION's attitude stays level, north).
- A home outside the geofence (the scenario's box and the uploaded fence) or off the
  globe is DENIED, as every other goal of the vehicle is.
- ACCEPTED is followed by HOME_POSITION. From then on the new home is what RTL returns
  to, what HOME_POSITION and GLOBAL_POSITION_INT ``relative_alt`` report and what
  relative mission altitudes are measured from.

Frames: geodetic on the wire (``protocol.frames``), ENU m inside. See docs/architecture.md,
MAVLink contract (commands).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol.mavlink import mavlink
from sitl_sim.autopilot.base import AutopilotBase, FloatArray

__all__ = ["HomeCommands"]

M = mavlink

_Result = tuple[int, str | None, list[Any]]


class HomeCommands(AutopilotBase):
    """DO_SET_HOME (see the module docstring)."""

    _goal_from_global: Callable[[float, float, float], FloatArray]
    _build: Callable[[int, float, Any], Any]

    def _cmd_set_home(self, p: list[float]) -> _Result:
        if math.isfinite(p[0]) and p[0] >= 0.5:
            home = self._pos_now()
        elif all(math.isfinite(c) for c in p[4:7]):
            home = self._goal_from_global(p[4], p[5], p[6])
        else:
            return M.MAV_RESULT_DENIED, "Set home denied: latitude, longitude and altitude needed", []
        if not (np.all(np.isfinite(home)) and self._inside_fence(home)):
            return M.MAV_RESULT_DENIED, "Set home denied: outside geofence", []
        self._home = np.array(home, dtype=float)
        self._home_lla = self.cfg.origin.geodetic(self._home)
        lat, lon, alt = self._home_lla
        self.notify(f"Home set to {lat:.7f}, {lon:.7f}, {alt:.2f} m")
        return M.MAV_RESULT_ACCEPTED, None, [self._build(M.MAVLINK_MSG_ID_HOME_POSITION, self._now, None)]

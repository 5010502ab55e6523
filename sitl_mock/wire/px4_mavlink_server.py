"""The MAVLink server with PX4's face, over the PX4 model (sim/px4_autopilot.py).

What differs from ArduCopter's on the wire, as the real PX4 SITL showed (../shared/PX4_SITL.md):
- HEARTBEAT autopilot 12 (PX4), base_mode 0x1d/0x9d in AUTO modes and 0x11/0x91 in OFFBOARD, system_status
  0 while preflight checks fail, 3 armable, 4 armed, 5 in a failsafe;
- it streams at once, asked or not, at PX4's rates (SET_MESSAGE_INTERVAL still changes them);
- DO_SET_MODE takes (1, main, sub); NAV_TAKEOFF's param7 is AMSL (NaN: MIS_TAKEOFF_ALT);
- PARAM_REQUEST_READ answers its parameters, integers bit-packed in PARAM_VALUE's float;
- its ports: UDP to 14540 (the onboard link, for the companion) and 14550 (a ground station); TCP 5760 stays.
"""
from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_mock.sim.autopilot import MavResult, SetMode, Takeoff
from sitl_mock.sim.faults import LinkFaultModel
from sitl_mock.sim.px4_autopilot import INT_PARAMS, Px4Autopilot, Px4Mode, px4_custom_mode
from sitl_mock.wire.mavlink_server import _ID, GeoOrigin, MavlinkServer, _as_int, _BadValue, _Schedule

PX4_ENDPOINTS = ("tcpin:127.0.0.1:5760", "udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")

# What the SITL streamed unasked (Hz).
PX4_STREAM_RATES_HZ = {
    "HEARTBEAT": 1.0, "ATTITUDE": 100.0, "GLOBAL_POSITION_INT": 50.0, "LOCAL_POSITION_NED": 30.0,
    "DISTANCE_SENSOR": 10.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 5.0, "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5,
}
_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
               | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)          # 0x1d
_OFFBOARD_FLAGS = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED  # 0x11


def pack_param(name: str, value: float) -> tuple[float, int]:
    """PARAM_VALUE's (float, type): PX4 puts an integer's bytes in the float."""
    if name in INT_PARAMS:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_REAL32


class Px4MavlinkServer(MavlinkServer):
    def __init__(self, autopilot: Px4Autopilot, endpoints: list[str] | tuple[str, ...] = PX4_ENDPOINTS,
                 origin: GeoOrigin = GeoOrigin(), signing_key: bytes | None = None,
                 link_faults: LinkFaultModel | None = None):
        super().__init__(autopilot, endpoints, origin, signing_key, link_faults)
        self._commands[mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH] = \
            lambda client, cmd: self.autopilot.command(SetMode(Px4Mode.AUTO_RTL))
        self._commands[mavlink.MAV_CMD_NAV_LOITER_UNLIM] = \
            lambda client, cmd: self.autopilot.command(SetMode(Px4Mode.AUTO_LOITER))

    def _new_schedule(self) -> _Schedule:
        intervals = {_ID[name]: 1.0 / hz for name, hz in PX4_STREAM_RATES_HZ.items()}
        return _Schedule(interval_s=dict(intervals), defaults_s=intervals)

    def _set_mode(self, base_mode: int, custom_mode: int) -> MavResult:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MavResult.DENIED
        return self.autopilot.command(SetMode(custom_mode))

    def _cmd_set_mode(self, client, cmd) -> MavResult:
        main, sub = _as_int(cmd.params[1]), _as_int(cmd.params[2])
        return self._set_mode(_as_int(cmd.params[0]), px4_custom_mode(main, sub))

    def _cmd_takeoff(self, client, cmd) -> MavResult:
        if math.isnan(cmd.z):
            return self.autopilot.command(Takeoff(math.nan))
        if not math.isfinite(cmd.z):
            raise _BadValue(cmd.z)
        home_amsl_m = self.origin.to_global(*self.autopilot.home_local)[2] / 1000.0
        return self.autopilot.command(Takeoff(cmd.z - home_amsl_m))

    def _param_on_wire(self, name: str, value: float) -> tuple[float, int]:
        return pack_param(name, value)                 # integers bit-packed, as PX4 does

    def _heartbeat(self, client, fresh_only: bool):
        ap = self.autopilot
        base_mode = _OFFBOARD_FLAGS if ap.mode == Px4Mode.OFFBOARD else _AUTO_FLAGS
        if ap.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if not ap.ready:
            status = mavlink.MAV_STATE_UNINIT
        elif ap.in_failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode,
                                          int(ap.mode), status)

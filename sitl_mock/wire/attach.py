"""A camera world for a real autopilot SITL: `sitl-mock attach`.

ArduPilot's ArduCopter SITL (see config/ardupilot/README.md) flies the real
autopilot and, with SIM_SHIP_ENABLE, carries a moving deck (its ship
simulation) that takes a vehicle sitting on it along. What it lacks is a
camera. `Attach` is that camera: it connects to a spare SITL port (5763 by
default), reads the vehicle's true pose and the ship's, renders the downward
camera with sitl_mock's renderer and serves the frames on the frame stream
(`sitl_mock.wire.frame_stream`), so the companion (on 5760, with
`--camera sim:127.0.0.1:5600`) flies against the real autopilot exactly as it
does against the mock. It also judges every touchdown by that ground truth.

Sources of truth, in order of preference
----------------------------------------
* vehicle position: SIM_STATE (the simulator's own lat/lon/alt and NED
  velocity; ArduPilot sends it with SIMSTATE), else SIMSTATE lat/lng, else
  GLOBAL_POSITION_INT (the EKF's);
* vehicle attitude: SIM_STATE / SIMSTATE roll, pitch, yaw, else ATTITUDE;
* height: SIM_STATE alt minus the origin's altitude, else
  GLOBAL_POSITION_INT relative_alt;
* deck: the ship (system 17): GLOBAL_POSITION_INT at 5 Hz (velocity in vx, vy),
  ATTITUDE (yaw), extrapolated with that velocity and yaw rate between reports.
  The ship's deck is at ground level, so the deck is drawn with height 0.

Local frame: north/east metres from a fixed origin (the first HOME_POSITION,
else the first vehicle fix), by a flat-earth approximation, good to
millimetres over the few tens of metres a flight covers. Home moves when the
vehicle arms on the moving deck; the origin does not.

Timeline: every frame is stamped in seconds on the SITL's time_boot_ms
timeline: the last time_boot_ms received from the vehicle plus the monotonic
time since then times the SITL speedup (never going backwards). A frame is
rendered from the pose at its capture time and published latency_s later, as
`sitl_mock.sim.camera_feed` does.

This module uses nothing from `companion` but (through the frame stream)
`companion.frame_protocol`.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from sitl_mock.wire.background import BackgroundLoop
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformConfig, PlatformPose
from sitl_mock.sim.tracking_error import ErrorStats

log = logging.getLogger(__name__)

DEFAULT_CONNECT = "tcp:127.0.0.1:5763"
DEFAULT_FRAME_HOST = "127.0.0.1"
DEFAULT_FRAME_PORT = 5600
SHIP_SYSTEM_ID = 17
# 254, not a ground station's 255: ArduPilot's GCS failsafe listens to SYSID_MYGCS (255) only, so the
# camera world's heartbeats never hide a lost ground station.
DEFAULT_SOURCE_SYSTEM = 254
DEFAULT_SOURCE_COMPONENT = 190
EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, as ArduPilot's flat-earth helpers use

MAV_LANDED_STATE_ON_GROUND = 1
# message id -> rate (Hz) asked of the vehicle on our port
STREAMS_HZ = {
    "ATTITUDE": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "LOCAL_POSITION_NED": 10.0,
    "SIMSTATE": 50.0,  # ArduPilot sends SIM_STATE along with it
    "HOME_POSITION": 1.0,
    "EXTENDED_SYS_STATE": 10.0,
    "HEARTBEAT": 1.0,
}
_STREAM_IDS = {"ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "LOCAL_POSITION_NED": 32, "SIMSTATE": 164,
               "HOME_POSITION": 242, "EXTENDED_SYS_STATE": 245, "HEARTBEAT": 0}
_REQUEST_EVERY_S = 5.0  # re-ask for streams until the truth arrives (a fresh SITL may drop early requests)
_MAX_EXTRAPOLATION_S = 1.0  # beyond this a stale report is held, not extrapolated further


# --------------------------------------------------------------------------
# Geometry


@dataclass(frozen=True)
class GeoOrigin:
    """The fixed origin of the local north/east frame."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0  # AMSL of the ground (and deck) at the origin

    def to_ne(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return latlon_to_ne(self.lat_deg, self.lon_deg, lat_deg, lon_deg)


def latlon_to_ne(lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """North/east metres of (lat, lon) from (lat0, lon0), flat earth (equirectangular at lat0)."""
    dlon = (lon_deg - lon0_deg + 180.0) % 360.0 - 180.0
    north = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    east = math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return north, east


def ne_to_latlon(lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Inverse of latlon_to_ne."""
    lat = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat, lon


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------
# Time


class SitlClock:
    """The SITL's time_boot_ms timeline, in seconds, estimated between messages.

    now = last time_boot_ms received + (monotonic time since) * speedup,
    never earlier than a value already returned.
    """

    def __init__(self, speedup: float = 1.0, monotonic: Callable[[], float] = time.monotonic):
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        self.speedup = speedup
        self._monotonic = monotonic
        self._anchor: tuple[float, float] | None = None  # (sitl_s, monotonic_s)
        self._last_out = -math.inf

    @property
    def valid(self) -> bool:
        return self._anchor is not None

    def update(self, time_boot_ms: int, mono_s: float | None = None) -> None:
        t = time_boot_ms / 1000.0
        mono = self._monotonic() if mono_s is None else mono_s
        if self._anchor is not None and t < self._anchor[0] - 5.0:
            self._last_out = -math.inf  # the SITL restarted: follow it back
        elif self._anchor is not None and t <= self._anchor[0]:
            return  # an older (or same) stamp carries no news
        self._anchor = (t, mono)

    def now(self, mono_s: float | None = None) -> float | None:
        if self._anchor is None:
            return None
        mono = self._monotonic() if mono_s is None else mono_s
        t0, m0 = self._anchor
        t = max(t0 + (mono - m0) * self.speedup, self._last_out)
        self._last_out = t
        return t


# --------------------------------------------------------------------------
# Truth tracking


@dataclass(frozen=True)
class VehiclePose:
    """The vehicle's true pose in the local frame (NED, metres; attitude ZYX Euler, radians)."""

    t_s: float
    north: float
    east: float
    down: float
    roll: float
    pitch: float
    yaw: float
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0

    @property
    def height_m(self) -> float:
        return -self.down

    def p_world(self) -> np.ndarray:
        return np.array([self.north, self.east, self.down])

    def at(self, t_s: float) -> VehiclePose:
        dt = min(max(t_s - self.t_s, -_MAX_EXTRAPOLATION_S), _MAX_EXTRAPOLATION_S)
        return replace(self, t_s=t_s, north=self.north + self.vn * dt, east=self.east + self.ve * dt,
                       down=min(self.down + self.vd * dt, 0.0))


@dataclass(frozen=True)
class DeckState:
    """The deck's centre (local frame), heading and velocity at t_s."""

    t_s: float
    north: float
    east: float
    yaw: float
    vn: float = 0.0
    ve: float = 0.0
    yaw_rate: float = 0.0
    height_m: float = 0.0

    def at(self, t_s: float) -> DeckState:
        dt = min(max(t_s - self.t_s, -_MAX_EXTRAPOLATION_S), _MAX_EXTRAPOLATION_S)
        return replace(self, t_s=t_s, north=self.north + self.vn * dt, east=self.east + self.ve * dt,
                       yaw=wrap_pi(self.yaw + self.yaw_rate * dt))

    def pose(self) -> PlatformPose:
        return PlatformPose(self.north, self.east, self.yaw, self.height_m)


class TruthTracker:
    """Turns MAVLink messages of the vehicle and of the ship into VehiclePose and DeckState.

    Pure: `handle(msg_type, fields, src_system, t_s, src_component)` with t_s the
    SITL time the message stands for. Message fields are pymavlink's
    (msg.to_dict()). Only the autopilot itself (its system and component) counts
    as the vehicle: a companion on another port shares its system id, and the
    autopilot forwards the companion's heartbeats here too.
    """

    def __init__(self, vehicle_system: int | None = None, ship_system: int = SHIP_SYSTEM_ID,
                 origin: GeoOrigin | None = None, deck_height_m: float = 0.0, vehicle_component: int | None = None):
        self.vehicle_system = vehicle_system
        # ArduPilot's autopilot is component 1 (MAV_COMP_ID_AUTOPILOT1); learned with the system id otherwise.
        self.vehicle_component = vehicle_component if vehicle_component is not None or vehicle_system is None else 1
        self.ship_system = ship_system
        self.origin = origin
        self.deck_height_m = deck_height_m
        self.vehicle: VehiclePose | None = None
        self.deck: DeckState | None = None
        self.armed: bool | None = None
        self.landed_state: int | None = None
        self._att: tuple[float, float, float] | None = None    # EKF attitude (fallback)
        self._truth_att = False                                   # attitude comes from SIM_STATE / SIMSTATE
        self._have_sim_state = False
        self._rel_alt_m: float | None = None
        self._v_ned = (0.0, 0.0, 0.0)
        self._ship_yaw: float | None = None
        self._ship_yaw_rate = 0.0

    def is_vehicle(self, src_system: int, msg_type: str, fields: dict, src_component: int | None = None) -> bool:
        if src_system == self.ship_system:
            return False
        if self.vehicle_system is None:
            # The first autopilot heartbeat names the vehicle (a GCS, a companion or the ship never counts).
            if (msg_type == "HEARTBEAT" and fields.get("type") not in (6, 10, 11, 18, 27)
                    and fields.get("autopilot") != 8):
                self.vehicle_system = src_system
                self.vehicle_component = src_component if src_component is not None else 1
            else:
                return False
        return src_system == self.vehicle_system and (src_component is None or src_component == self.vehicle_component)

    def handle(self, msg_type: str, fields: dict, src_system: int, t_s: float, src_component: int | None = None) -> None:
        if src_system == self.ship_system:
            self._handle_ship(msg_type, fields, t_s)
        elif self.is_vehicle(src_system, msg_type, fields, src_component):
            self._handle_vehicle(msg_type, fields, t_s)

    # -- vehicle -------------------------------------------------------------------
    def _handle_vehicle(self, msg_type: str, f: dict, t_s: float) -> None:
        if msg_type == "HEARTBEAT":
            self.armed = bool(f["base_mode"] & 128)
        elif msg_type == "STATUSTEXT":
            # The 1 Hz heartbeat can miss a disarm that lasts the paper's 1 s rest; ArduPilot says it at once.
            if f.get("text", "").startswith("Disarming motors"):
                self.armed = False
            elif f.get("text", "").startswith("Arming motors"):
                self.armed = True
        elif msg_type == "EXTENDED_SYS_STATE":
            self.landed_state = f["landed_state"]
        elif msg_type == "HOME_POSITION":
            if self.origin is None:
                self.origin = GeoOrigin(f["latitude"] / 1e7, f["longitude"] / 1e7, f["altitude"] / 1000.0)
        elif msg_type == "ATTITUDE":
            self._att = (f["roll"], f["pitch"], f["yaw"])
            if not self._truth_att:
                self._update_vehicle(t_s, attitude=self._att)
        elif msg_type == "GLOBAL_POSITION_INT":
            self._rel_alt_m = f["relative_alt"] / 1000.0
            if self.origin is None and (f["lat"] or f["lon"]):
                self.origin = GeoOrigin(f["lat"] / 1e7, f["lon"] / 1e7, (f["alt"] - f["relative_alt"]) / 1000.0)
            if not self._have_sim_state:
                self._v_ned = (f["vx"] / 100.0, f["vy"] / 100.0, f["vz"] / 100.0)
                latlon = None if self._truth_att else (f["lat"] / 1e7, f["lon"] / 1e7)
                self._update_vehicle(t_s, latlon=latlon, down=-self._rel_alt_m)
        elif msg_type == "SIM_STATE":
            self._have_sim_state = self._truth_att = True
            self._v_ned = (f["vn"], f["ve"], f["vd"])
            lat = f["lat_int"] / 1e7 if f.get("lat_int") else f["lat"] / (1e7 if abs(f["lat"]) > 360 else 1.0)
            lon = f["lon_int"] / 1e7 if f.get("lon_int") else f["lon"] / (1e7 if abs(f["lon"]) > 360 else 1.0)
            if self.origin is None and (lat or lon):
                self.origin = GeoOrigin(lat, lon, f["alt"])
            down = -(f["alt"] - self.origin.alt_m) if self.origin is not None else None
            self._update_vehicle(t_s, latlon=(lat, lon), attitude=(f["roll"], f["pitch"], f["yaw"]), down=down)
        elif msg_type == "SIMSTATE" and not self._have_sim_state:
            self._truth_att = True
            down = None if self._rel_alt_m is None else -self._rel_alt_m
            self._update_vehicle(t_s, latlon=(f["lat"] / 1e7, f["lng"] / 1e7),
                                 attitude=(f["roll"], f["pitch"], f["yaw"]), down=down)

    def _update_vehicle(self, t_s: float, latlon: tuple[float, float] | None = None,
                        attitude: tuple[float, float, float] | None = None, down: float | None = None) -> None:
        old = self.vehicle
        if old is None:
            if latlon is None or self.origin is None:
                return
            old = VehiclePose(t_s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            if attitude is None and self._att is not None:
                attitude = self._att
            if down is None and self._rel_alt_m is not None:
                down = -self._rel_alt_m
        if latlon is not None and self.origin is not None:
            n, e = self.origin.to_ne(*latlon)
        else:
            o = old.at(t_s)
            n, e = o.north, o.east
        r, p, y = attitude if attitude is not None else (old.roll, old.pitch, old.yaw)
        d = old.down if down is None else min(down, 0.0)
        vn, ve, vd = self._v_ned
        self.vehicle = VehiclePose(t_s, n, e, d, r, p, y, vn, ve, vd)

    # -- ship ---------------------------------------------------------------------
    def _handle_ship(self, msg_type: str, f: dict, t_s: float) -> None:
        if msg_type == "ATTITUDE":
            self._ship_yaw = f["yaw"]
            self._ship_yaw_rate = f["yawspeed"]
            if self.deck is not None:
                d = self.deck.at(t_s)
                self.deck = replace(d, yaw=f["yaw"], yaw_rate=f["yawspeed"])
        elif msg_type == "GLOBAL_POSITION_INT" and self.origin is not None:
            n, e = self.origin.to_ne(f["lat"] / 1e7, f["lon"] / 1e7)
            vn, ve = f["vx"] / 100.0, f["vy"] / 100.0
            if self._ship_yaw is not None:
                yaw = self._ship_yaw if self.deck is None else self.deck.at(t_s).yaw
            elif math.hypot(vn, ve) > 0.05:
                yaw = math.atan2(ve, vn)
            else:
                yaw = math.radians(f["hdg"] / 100.0) if f["hdg"] != 65535 else 0.0
            self.deck = DeckState(t_s, n, e, yaw, vn, ve, self._ship_yaw_rate, self.deck_height_m)

    def vehicle_at(self, t_s: float) -> VehiclePose | None:
        return None if self.vehicle is None else self.vehicle.at(t_s)

    def deck_at(self, t_s: float) -> DeckState | None:
        return None if self.deck is None else self.deck.at(t_s)


class UgvDeck:
    """`--ugv`: sitl_mock's own UGV drives the deck (drawn only: the SITL does not carry a vehicle on it)."""

    def __init__(self, seed: int = 0, dt_s: float = 0.01, deck_height_m: float = 0.0):
        from sitl_mock.sim.ugv import Ugv, UgvConfig
        self.ugv = Ugv(UgvConfig(), np.random.default_rng(seed))
        self.dt_s = dt_s
        self.deck_height_m = deck_height_m
        self.t_s: float | None = None

    def at(self, t_s: float) -> DeckState:
        if self.t_s is None:
            self.t_s = t_s
        while self.t_s + self.dt_s <= t_s:
            self.ugv.step(self.t_s, self.dt_s)
            self.t_s += self.dt_s
        s = self.ugv.state
        v = self.ugv.v_world()
        return DeckState(t_s, s.north, s.east, s.yaw, float(v[0]), float(v[1]), s.w_radps, self.deck_height_m)


# --------------------------------------------------------------------------
# Touchdown judge


@dataclass
class Touchdown:
    """One touchdown, judged by the ground truth (local frame, metres, SITL seconds)."""

    index: int
    t_contact_s: float
    detected_by: str              # "height" (true height above the deck) or "on_ground" (the land detector)
    north_m: float
    east_m: float
    deck_north_m: float
    deck_east_m: float
    error_m: float                # horizontal distance of the drone centre from the deck centre at contact
    error_fwd_m: float            # the same in the deck's frame
    error_right_m: float
    on_deck: bool                 # inside the deck square (rotated by its yaw) at contact
    vz_mps: float                 # descent speed at contact (down positive)
    t_on_ground_s: float | None = None   # EXTENDED_SYS_STATE first said ON_GROUND
    t_disarm_s: float | None = None
    rode_away: bool | None = None        # disarmed, it stayed on the deck and moved with it (see TouchdownJudge)
    ride_error_m: float | None = None    # the largest distance from the deck centre while riding
    ride_drift_m: float | None = None    # how far it moved on the deck (relative to the deck) while riding
    ride_s: float = 0.0                  # how long it was seen riding
    outcome: str = "pending"             # "rode away", "fell off", "took off", "not disarmed", "pending"

    def line(self) -> str:
        where = "ON deck" if self.on_deck else "OFF deck"
        ride = {True: "rode away", False: "did not ride", None: "ride ?"}[self.rode_away]
        og = "" if self.t_on_ground_s is None else f" on_ground +{self.t_on_ground_s - self.t_contact_s:.2f}s"
        dis = "" if self.t_disarm_s is None else f" disarm +{self.t_disarm_s - self.t_contact_s:.2f}s"
        return (f"touchdown {self.index}: t={self.t_contact_s:.2f}s {where} error {self.error_m:.3f} m "
                f"(fwd {self.error_fwd_m:+.3f}, right {self.error_right_m:+.3f}) vz {self.vz_mps:+.2f} m/s "
                f"by {self.detected_by}{og}{dis}; {ride} ({self.outcome})")


def summary_line(touchdowns: Sequence[Touchdown]) -> str:
    """One line over all touchdowns: how many on the deck, the error statistics, how many rode away."""
    n = len(touchdowns)
    if n == 0:
        return "touchdowns: 0"
    errors = np.array([t.error_m for t in touchdowns])
    on = sum(t.on_deck for t in touchdowns)
    rode = sum(t.rode_away is True for t in touchdowns)
    judged = sum(t.rode_away is not None for t in touchdowns)
    return (f"touchdowns: {n}, on deck {on}/{n}, error mean {errors.mean():.3f} m median {np.median(errors):.3f} m "
            f"max {errors.max():.3f} m, rode away {rode}/{judged} judged")


def _in_deck_frame(v: VehiclePose, deck: DeckState) -> tuple[float, float]:
    """(forward, right) of the drone from the deck's centre, in the deck's heading frame."""
    dn, de = v.north - deck.north, v.east - deck.east
    c, s = math.cos(deck.yaw), math.sin(deck.yaw)
    return c * dn + s * de, -s * dn + c * de


class TouchdownJudge:
    """Detects touchdowns from true samples and judges them.

    Contact: while airborne (the drone has been higher than airborne_m above the
    deck), its height above the deck below contact_m with a vertical speed
    under contact_vz_mps, or the land detector saying ON_GROUND. After the
    disarm, until ride_check_s later or the next arming (the paper's cycles rest
    1 s), every sample must be on the deck (inside its square) and moving with
    it (where it sits on the deck within ride_drift_m of where it sat at the
    disarm); riding so for at least min_ride_s means it rode away.

    Moving with it is told by positions, not velocities: on ArduCopter's SITL
    with its GPS off (SIM_GPS1_ENABLE 0), SIM_STATE's velocity of a drone riding
    the deck pointed 20 degrees off the deck's, 0.19 m/s apart, while its
    position kept within 5 cm of the deck's.
    """

    def __init__(self, platform_size_m: float = 1.0, contact_m: float = 0.1, contact_vz_mps: float = 0.5,
                 airborne_m: float = 0.3, ride_check_s: float = 5.0, ride_drift_m: float = 0.25,
                 min_ride_s: float = 0.5,
                 on_touchdown: Callable[[Touchdown], None] | None = None):
        self.platform_size_m = platform_size_m
        self.contact_m = contact_m
        self.contact_vz_mps = contact_vz_mps
        self.airborne_m = airborne_m
        self.ride_check_s = ride_check_s
        self.ride_drift_m = ride_drift_m
        self.min_ride_s = min_ride_s
        self.on_touchdown = on_touchdown  # called when a touchdown is final
        self.touchdowns: list[Touchdown] = []
        self._airborne = False
        self._open: Touchdown | None = None
        self._seat: tuple[float, float] = (0.0, 0.0)   # the open touchdown's place on the deck at its disarm

    def update(self, vehicle: VehiclePose, deck: DeckState, armed: bool | None = None,
               landed_state: int | None = None) -> None:
        t = vehicle.t_s
        deck = deck.at(t)
        h = vehicle.height_m - deck.height_m
        on_ground = landed_state == MAV_LANDED_STATE_ON_GROUND
        if self._open is not None:
            self._follow(self._open, vehicle, deck, h, armed, on_ground)
        if h > self.airborne_m and not on_ground:
            self._airborne = True
            return
        if not self._airborne:
            return
        by_height = h < self.contact_m and abs(vehicle.vd) < self.contact_vz_mps
        if by_height or on_ground:
            self._airborne = False
            self._contact(vehicle, deck, "height" if by_height else "on_ground", on_ground)

    def _contact(self, v: VehiclePose, deck: DeckState, by: str, on_ground: bool) -> None:
        if self._open is not None:
            self._finish(self._open, "took off" if self._open.t_disarm_s is None else self._open.outcome)
        fwd, right = _in_deck_frame(v, deck)
        td = Touchdown(len(self.touchdowns), v.t_s, by, v.north, v.east, deck.north, deck.east,
                       math.hypot(fwd, right), fwd, right, deck.pose().contains(v.north, v.east, self.platform_size_m),
                       v.vd, t_on_ground_s=v.t_s if on_ground else None)
        self.touchdowns.append(td)
        self._open = td

    def _follow(self, td: Touchdown, v: VehiclePose, deck: DeckState, h: float, armed: bool | None,
                on_ground: bool) -> None:
        if td.t_on_ground_s is None and on_ground:
            td.t_on_ground_s = v.t_s
        if td.t_disarm_s is None:
            if armed is False:
                td.t_disarm_s = v.t_s
                self._seat = _in_deck_frame(v, deck)
            elif h > self.airborne_m and not on_ground:
                self._finish(td, "took off")
            return
        if armed is not False or v.t_s - td.t_disarm_s >= self.ride_check_s:     # armed again, or seen enough
            td.rode_away = td.ride_s >= self.min_ride_s
            self._finish(td, "rode away" if td.rode_away else "not judged: armed again at once")
            return
        on = deck.pose().contains(v.north, v.east, self.platform_size_m)
        fwd, right = _in_deck_frame(v, deck)
        drift = math.hypot(fwd - self._seat[0], right - self._seat[1])
        if not (on and drift < self.ride_drift_m):
            td.rode_away = False
            self._finish(td, "fell off" if not on else "left behind")
            return
        td.ride_error_m = max(td.ride_error_m or 0.0, math.hypot(v.north - deck.north, v.east - deck.east))
        td.ride_drift_m = max(td.ride_drift_m or 0.0, drift)
        td.ride_s = v.t_s - td.t_disarm_s

    def _finish(self, td: Touchdown, outcome: str) -> None:
        td.outcome = outcome
        if td is self._open:
            self._open = None
        if self.on_touchdown is not None:
            self.on_touchdown(td)

    def close(self) -> None:
        """Report a touchdown still being judged (end of the run)."""
        if self._open is not None:
            td = self._open
            self._finish(td, "not disarmed" if td.t_disarm_s is None else "pending")


# --------------------------------------------------------------------------
# The attached camera world


@dataclass(frozen=True)
class _InFlight:
    seq: int
    t_capture_s: float
    release_mono_s: float
    frame: np.ndarray


class Attach(BackgroundLoop):
    """Camera world for a real SITL: truth from MAVLink, frames on the frame stream, touchdowns judged.

    connect: pymavlink connection string of a spare SITL port.
    frame_port: TCP port of the frame stream (0 picks a free one; see frame_address).
    rate_hz: camera rate (None: the camera config's, 60 Hz).
    speedup: the SITL's --speedup (for the clock estimate between messages).
    ugv: draw sitl_mock's own UGV as the deck instead of the SITL's ship.
    `run()` blocks (until duration_s of SITL time, or stop()); `start()`/`stop()` run it in a thread.
    """

    thread_name = "attach"

    def __init__(self, connect: str = DEFAULT_CONNECT, frame_host: str = DEFAULT_FRAME_HOST,
                 frame_port: int = DEFAULT_FRAME_PORT, rate_hz: float | None = None, platform_size_m: float = 1.0,
                 speedup: float = 1.0, camera: CameraConfig | None = None, seed: int = 0, ugv: bool = False,
                 deck_height_m: float = 0.0, source_system: int = DEFAULT_SOURCE_SYSTEM,
                 source_component: int = DEFAULT_SOURCE_COMPONENT, connect_timeout_s: float = 30.0,
                 printer: Callable[[str], None] | None = print):
        from sitl_mock.wire.frame_stream import FrameServer  # late: keeps the pure parts importable alone
        camera = camera or CameraConfig()
        if rate_hz is not None:
            camera = replace(camera, rate_hz=rate_hz)
        if not camera.rate_hz > 0:
            raise ValueError("rate must be > 0")
        self.camera_config = camera
        self.platform = PlatformConfig(size_m=platform_size_m, height_m=deck_height_m)
        self.connect = connect
        self.speedup = speedup
        self.source_system = source_system
        self.source_component = source_component
        self.connect_timeout_s = connect_timeout_s
        self.printer = printer
        self.clock = SitlClock(speedup)
        self.tracker = TruthTracker(deck_height_m=deck_height_m)
        self.ugv = UgvDeck(seed, deck_height_m=deck_height_m) if ugv else None
        self.judge = TouchdownJudge(platform_size_m, on_touchdown=self._report)
        self.renderer = DownwardCamera(camera, self.platform, seed)
        self.server = FrameServer(frame_host, frame_port)
        self.frames_published = 0
        self.errors = ErrorStats()         # deck centre minus drone, in its heading frame, at each capture in the air
        self.last_frame_t_s: float | None = None
        self.messages = 0
        self._in_flight: deque[_InFlight] = deque()
        self._seq = 0
        self._conn = None
        BackgroundLoop.__init__(self)
        self._closed = False
        self._lock = threading.Lock()

    # -- results ---------------------------------------------------------------------
    @property
    def touchdowns(self) -> list[Touchdown]:
        return self.judge.touchdowns

    @property
    def frame_address(self) -> tuple[str, int]:
        return self.server.address

    def summary(self) -> str:
        return summary_line(self.touchdowns)

    def sitl_time_s(self) -> float | None:
        return self.clock.now()

    def deck_at(self, t_s: float) -> DeckState | None:
        with self._lock:
            if self.ugv is not None:
                return self.ugv.at(t_s)
            return self.tracker.deck_at(t_s)

    def vehicle_at(self, t_s: float) -> VehiclePose | None:
        with self._lock:
            return self.tracker.vehicle_at(t_s)

    def set_param(self, name: str, value: float) -> bool:
        """PARAM_SET on the SITL (e.g. SIM_GPS1_ENABLE 0 to take its GPS away); False if not connected yet."""
        from pymavlink import mavutil
        with self._lock:
            conn = self._conn
            if conn is None:
                return False
            conn.mav.param_set_send(conn.target_system or 1, conn.target_component or 1, name.encode(), float(value),
                                    mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            return True

    def _report(self, td: Touchdown) -> None:
        if self.printer is not None:
            self.printer(td.line())

    # -- running ---------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Connect, then serve until stop() or until duration_s of SITL time has passed since the first message."""
        try:
            self._loop(duration_s)
        finally:
            self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.judge.close()
        self.server.close()
        if self._conn is not None:
            self._conn.close()

    def _open(self):
        from pymavlink import mavutil
        deadline = time.monotonic() + self.connect_timeout_s
        while True:
            try:
                return mavutil.mavlink_connection(self.connect, source_system=self.source_system,
                                                  source_component=self.source_component, autoreconnect=True)
            except OSError:
                if time.monotonic() > deadline or self._stop.is_set():
                    raise
                self._stop.wait(0.5)

    def _loop(self, duration_s: float | None) -> None:
        self._conn = conn = self._open()
        period_wall = 1.0 / (self.camera_config.rate_hz * self.speedup)
        latency_wall = self.camera_config.latency_s / self.speedup
        last_hb = last_req = -math.inf
        next_capture = time.monotonic()
        t_first: float | None = None
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb >= 1.0:
                conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
                last_hb = now
            if now - last_req >= _REQUEST_EVERY_S and (self.tracker.vehicle is None or self.tracker.origin is None
                                                       or now - last_req >= 30.0):
                self._request_streams(conn)
                last_req = now
            self._drain(conn)
            t_sitl = self.clock.now()
            if t_sitl is not None:
                if t_first is None:
                    t_first = t_sitl
                if duration_s is not None and t_sitl - t_first >= duration_s:
                    return
            now = time.monotonic()
            if now >= next_capture:
                self._capture(now, now + latency_wall)
                next_capture += period_wall
                if next_capture <= now:  # never a burst after a stall
                    next_capture = now + period_wall
            self._release(time.monotonic())
            self.server.poll()
            wake = min(next_capture, self._in_flight[0].release_mono_s if self._in_flight else math.inf,
                       time.monotonic() + 0.005)
            delay = wake - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def _request_streams(self, conn) -> None:
        target = self.tracker.vehicle_system or 1
        for name, hz in STREAMS_HZ.items():
            conn.mav.command_long_send(target, 1, 511, 0, _STREAM_IDS[name], 1e6 / hz, 0, 0, 0, 0, 0)
        # Older firmware without SET_MESSAGE_INTERVAL: the classic stream groups.
        conn.mav.request_data_stream_send(target, 1, 0, 10, 1)

    def _drain(self, conn) -> None:
        for _ in range(1000):
            msg = conn.recv_msg()
            if msg is None:
                return
            msg_type = msg.get_type()
            if msg_type == "BAD_DATA":
                continue
            self.messages += 1
            fields = msg.to_dict()
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            mono = time.monotonic()
            with self._lock:
                is_vehicle = self.tracker.is_vehicle(src, msg_type, fields, comp)
                if is_vehicle and "time_boot_ms" in fields:
                    self.clock.update(fields["time_boot_ms"], mono)
                t = self.clock.now(mono)
                if t is None:
                    continue
                self.tracker.handle(msg_type, fields, src, t, comp)
                if is_vehicle and msg_type in ("SIM_STATE", "SIMSTATE", "GLOBAL_POSITION_INT", "HEARTBEAT",
                                               "EXTENDED_SYS_STATE", "STATUSTEXT"):
                    v = self.tracker.vehicle
                    deck = self.ugv.at(t) if self.ugv is not None else self.tracker.deck
                    if v is not None and deck is not None:
                        self.judge.update(v.at(t), deck, self.tracker.armed, self.tracker.landed_state)

    def _capture(self, mono: float, release_mono: float) -> None:
        t = self.clock.now(mono)
        if t is None:
            return
        v = self.vehicle_at(t)
        deck = self.deck_at(t)
        if v is None or deck is None:
            return
        frame = self.renderer.render(v.p_world(), v.roll, v.pitch, v.yaw, deck.pose())
        if v.height_m - deck.height_m > self.judge.contact_m:
            dn, de = deck.north - v.north, deck.east - v.east
            c, sn = math.cos(v.yaw), math.sin(v.yaw)
            self.errors.add(c * dn + sn * de, -sn * dn + c * de)
        self._in_flight.append(_InFlight(self._seq, t, release_mono, frame))
        self._seq += 1

    def _release(self, mono: float) -> None:
        while self._in_flight and self._in_flight[0].release_mono_s <= mono:
            f = self._in_flight.popleft()
            self.server.publish(f.seq, f.t_capture_s, f.frame)
            self.frames_published += 1
            self.last_frame_t_s = f.t_capture_s


# --------------------------------------------------------------------------
# CLI


def build_parser(prog: str = "sitl-mock attach") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Camera world for a real ArduPilot SITL with its ship "
                                "simulation: renders the downward camera from the SITL's truth, serves the frame "
                                "stream and judges touchdowns.")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"SITL MAVLink port (default {DEFAULT_CONNECT})")
    p.add_argument("--frame-host", default=DEFAULT_FRAME_HOST, help="frame stream host (default %(default)s)")
    p.add_argument("--frame-port", type=int, default=DEFAULT_FRAME_PORT, help="frame stream port (default %(default)s)")
    p.add_argument("--rate", type=float, default=None, help="camera rate, Hz (default: the camera config's, 60)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many SITL seconds (default: run until Ctrl-C)")
    p.add_argument("--platform-size", type=float, default=1.0, help="deck side, m (default %(default)s)")
    p.add_argument("--speedup", type=float, default=1.0, help="the SITL's --speedup (default %(default)s)")
    p.add_argument("--ugv", action="store_true", help="draw sitl_mock's own UGV as the deck instead of the ship "
                   "(the SITL does not carry the drone on it)")
    p.add_argument("--seed", type=int, default=0, help="renderer seed (default %(default)s)")
    return p


def run_attach(argv: Sequence[str] | None = None) -> int:
    """`sitl-mock attach [options]`; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    attach = Attach(connect=args.connect, frame_host=args.frame_host, frame_port=args.frame_port, rate_hz=args.rate,
                    platform_size_m=args.platform_size, speedup=args.speedup, ugv=args.ugv, seed=args.seed)
    host, port = attach.frame_address
    print(f"attach: {args.connect} -> frames on {host}:{port} at {attach.camera_config.rate_hz:g} Hz", flush=True)
    try:
        import signal
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: attach._stop.set())
    except (ImportError, ValueError):
        pass
    try:
        attach.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        attach.close()
    print(f"attach: {attach.frames_published} frames published", flush=True)
    print(attach.summary(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(run_attach(sys.argv[1:]))

"""What the autopilot reports, kept for a short while, and the one rule that pairs a frame with it. Pure.

The link fills a `TelemetryHistory` from MAVLink messages; the lockstep harness
fills one from the simulated autopilot's sensors. Both read it with
`TelemetryHistory.at(t)` at a frame's capture time, so a campaign pairs frames
with telemetry exactly as the drone does (DESIGN.md "Time": each frame with
the attitude and height nearest its timestamp, not the latest telemetry).
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from companion.core.pipeline import Telemetry

# Times are autopilot seconds. A message that carries time_boot_ms is stamped with it; one that does
# not is stamped with its arrival on the timeline, which is None until the timeline has a sample.
@dataclass(frozen=True)
class Attitude:
    t: float
    roll: float                                   # rad
    pitch: float
    yaw: float
    rates: tuple[float, float, float]             # body roll, pitch, yaw rates, rad/s


@dataclass(frozen=True)
class LocalPosition:
    t: float
    p_ned: tuple[float, float, float]             # m, local NED (the world frame)
    v_ned: tuple[float, float, float]             # m/s


@dataclass(frozen=True)
class Rangefinder:
    """The downward rangefinder. A reading below the sensor's minimum (DISTANCE_SENSOR min_distance) is
    kept as the minimum, and is in range: "closer than the minimum" means very low, not absent (a drone
    resting on the deck reads below it: ArduPilot's SITL reports 0 there). A reading at or beyond the
    maximum is not in range: the ground is somewhere further away."""

    t: float
    distance_m: float
    in_range: bool
    min_m: float = 0.0                            # the sensor's minimum distance


@dataclass(frozen=True)
class Vehicle:
    t: float | None
    armed: bool
    custom_mode: int
    mode_name: str
    landed_state: int                             # MAV_LANDED_STATE (EXTENDED_SYS_STATE); 0 undefined
    system_status: int                            # MAV_STATE


@dataclass(frozen=True)
class Home:
    t: float | None
    p_ned: tuple[float, float, float]             # m, local NED; ArduCopter sets it where it arms


@dataclass(frozen=True)
class Battery:
    t: float | None
    voltage_v: float | None
    remaining_pct: float | None


S = TypeVar("S", Attitude, LocalPosition, Rangefinder)


class History(Generic[S]):
    """Snapshots of the last span_s of autopilot time, read at any time in that span.

    `at(t)` interpolates between the two snapshots around t (a camera frame falls between attitude
    samples) and gives the first or last snapshot for a t before or after them: no extrapolation.
    """

    def __init__(self, span_s: float, interpolate: Callable[[S, S, float], S]):
        self.span_s = span_s
        self._interpolate = interpolate
        self._items: deque[S] = deque()

    @property
    def latest(self) -> S | None:
        return self._items[-1] if self._items else None

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: S) -> None:
        if self._items and item.t <= self._items[-1].t:
            return                      # a repeat or a late arrival: what we have is as new
        self._items.append(item)
        while self._items[0].t < item.t - self.span_s:
            self._items.popleft()

    def at(self, t: float) -> S | None:
        if not self._items:
            return None
        i = bisect.bisect_left(self._items, t, key=lambda s: s.t)
        if i == 0:
            return self._items[0]
        if i == len(self._items):
            return self._items[-1]
        a, b = self._items[i - 1], self._items[i]
        return self._interpolate(a, b, (t - a.t) / (b.t - a.t))

    def clear(self) -> None:
        self._items.clear()


def nearest_reading(a: Rangefinder, b: Rangefinder, f: float) -> Rangefinder:
    """Range readings are not interpolated: between the deck and the ground a reading jumps by the deck's
    height, and a value in between would be neither."""
    return a if f < 0.5 else b


def _lerp(a: float, b: float, f: float) -> float:
    return a + (b - a) * f


def _lerp_angle(a: float, b: float, f: float) -> float:
    # The short way round: from 179 deg to -179 deg passes 180, not 0.
    return math.remainder(a + math.remainder(b - a, math.tau) * f, math.tau)


def _lerp3(a: tuple[float, ...], b: tuple[float, ...], f: float) -> tuple[float, float, float]:
    return tuple(_lerp(x, y, f) for x, y in zip(a, b))


def interpolate_attitude(a: Attitude, b: Attitude, f: float) -> Attitude:
    return Attitude(_lerp(a.t, b.t, f), _lerp_angle(a.roll, b.roll, f), _lerp_angle(a.pitch, b.pitch, f),
                    _lerp_angle(a.yaw, b.yaw, f), _lerp3(a.rates, b.rates, f))


def interpolate_position(a: LocalPosition, b: LocalPosition, f: float) -> LocalPosition:
    return LocalPosition(_lerp(a.t, b.t, f), _lerp3(a.p_ned, b.p_ned, f), _lerp3(a.v_ned, b.v_ned, f))


def rangefinder_reading(t: float, current_cm: int, min_cm: int, max_cm: int) -> Rangefinder:
    """A DISTANCE_SENSOR reading as the core needs it (see Rangefinder)."""
    # In range or not is decided from the distances alone, not from signal_quality: ArduPilot flags a
    # reading below the minimum as invalid, and for a drone on the deck that reading is the one we want.
    d_m, min_m, max_m = current_cm / 100.0, min_cm / 100.0, max_cm / 100.0
    return Rangefinder(t, min(max(d_m, min_m), max_m), d_m < max_m, min_m)



class TelemetryHistory:
    """The last span_s of attitude, position and rangefinder readings, and the vehicle's state as now."""

    def __init__(self, span_s: float = 2.0):
        self.attitudes: History[Attitude] = History(span_s, interpolate_attitude)
        self.positions: History[LocalPosition] = History(span_s, interpolate_position)
        self.ranges: History[Rangefinder] = History(span_s, nearest_reading)
        self.vehicle: Vehicle | None = None
        self.home: Home | None = None
        self.relative_alt: tuple[float | None, float] | None = None   # (t, m): GLOBAL_POSITION_INT, if used

    def clear(self) -> None:
        """Forget everything timed: the autopilot rebooted, its clock started again."""
        self.attitudes.clear()
        self.positions.clear()
        self.ranges.clear()
        self.home = None
        self.relative_alt = None

    def at(self, t: float) -> Telemetry:
        """Telemetry for the core at time t (a frame's capture time): attitude and position at t,
        interpolated; the rangefinder reading nearest t, its age the time between that reading and t
        (a late frame keeps the reading of its own moment); the vehicle's state as now."""
        att, pos = self.attitudes.at(t), self.positions.at(t)
        rf, veh, home = self.ranges.at(t), self.vehicle, self.home
        p_local = pos.p_ned if pos is not None else None
        return Telemetry(
            roll=att.roll if att else 0.0, pitch=att.pitch if att else 0.0, yaw=att.yaw if att else 0.0,
            p_local=p_local, v_local=pos.v_ned if pos is not None else None,
            range_m=rf.distance_m if rf is not None and rf.in_range else None,
            # Either side of t: a reading just after the frame describes it as well as one just before.
            range_age_s=abs(t - rf.t) if rf is not None else math.inf,
            range_min_m=rf.min_m if rf is not None else 0.0,
            alt_above_home_m=self._alt_above_home_m(home, p_local),
            armed=veh.armed if veh else False, mode=veh.mode_name if veh else "",
            landed_state=veh.landed_state if veh else 0,
        )

    def _alt_above_home_m(self, home: Home | None, p_local) -> float | None:
        if self.relative_alt is not None:       # PX4: GLOBAL_POSITION_INT.relative_alt, not its local z
            return self.relative_alt[1]
        return home.p_ned[2] - p_local[2] if home is not None and p_local is not None else None

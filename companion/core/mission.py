"""The mission state machine (section 3.1, Figure 2) and the automated cycle missions (section 4.2).

States LANDED, TAKING_OFF, TRACKING, LANDING, RELOCALIZING. The machine reads
what the pipeline has made of the frame (was the platform seen, how far off
it is, how high the UAV is) and the autopilot's telemetry, and decides which
vertical law applies, whether the horizontal controller runs, and what to ask
of the autopilot. It holds no clock: every call carries its time.

On ArduCopter a landed vehicle only leaves the ground through NAV_TAKEOFF
(velocity setpoints do not lift it), so TAKING_OFF first asks for GUIDED,
arming and a takeoff, then, once airborne, climbs with velocity setpoints so
that the horizontal controller follows the platform while climbing, as the
paper's TAKING_OFF does.

Touchdown: the paper's test (sonar low persistently and the IMU seeing
acceleration) cannot tell a deck moving at constant speed from the ground.
This one uses what can: the rangefinder low persistently, the autopilot's
landed state, and the UAV's ground velocity matching the platform's
estimated velocity (the deck carries it; the ground would stop it). On
touchdown it disarms at once, so the drone stays on the deck.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from companion.core.control import ControlConfig, hold_height_vz, landing_vz
from companion.core.requests import Arm, AutopilotRequest, Disarm, SetMode, Takeoff

# MAV_LANDED_STATE values, as the autopilot reports them.
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
MODE_GUIDED = "GUIDED"   # ArduCopter mode names, as the link and the simulator name custom_mode


class Signal(str, Enum):
    """An operator's signal (section 3.1): from a ground station, the cycle missions or the supervisor."""

    TAKEOFF = "takeoff"
    LAND = "land"
    ABORT = "abort"


class State(str, Enum):
    LANDED = "LANDED"
    TAKING_OFF = "TAKING_OFF"
    TRACKING = "TRACKING"
    LANDING = "LANDING"
    RELOCALIZING = "RELOCALIZING"


@dataclass(frozen=True)
class MissionConfig:
    loss_timeout_s: float = 0.5            # section 3.1: no detection for this long -> re-localize
    landing_error_max_m: float = 0.25      # section 3.1: horizontal error above this ...
    landing_error_below_m: float = 0.7     # ... while the rangefinder reads below this -> re-localize
    landing_error_persist_s: float = 0.0   # ... for at least this long (0: one frame, as the paper)
    tracking_height_tol_m: float = 0.15    # "nominal height reached"
    relocalize_ceiling_m: float = 10.0     # stop climbing here, hold and report the platform lost
    takeoff_altitude_m: float = 4.0        # NAV_TAKEOFF altitude above home (the deck)
    airborne_height_m: float = 0.3         # velocity control takes over from NAV_TAKEOFF above this
    touchdown_range_m: float = 0.15        # rangefinder reading that means "on the deck"
    touchdown_persist_s: float = 0.3
    touchdown_needs_landed_state: bool = True
    touchdown_velocity_tol_mps: float = 0.3
    request_retry_s: float = 1.0           # repeat an autopilot request that has not taken effect


@dataclass(frozen=True)
class Transition:
    """The mission changed state."""

    before: State
    after: State
    why: str

    def __str__(self) -> str:
        return f"{self.before.value} -> {self.after.value}: {self.why}"


@dataclass(frozen=True)
class PlatformLost:
    """RELOCALIZING reached its ceiling without seeing the platform: it holds there."""

    def __str__(self) -> str:
        return "platform lost: holding at the re-localization ceiling"


Event = Transition | PlatformLost


@dataclass(frozen=True)
class MissionInputs:
    t: float
    signals: frozenset[Signal]
    seen: bool                              # the platform was detected in this frame
    measured_error_m: float | None          # horizontal distance to the platform measured in this frame
    height_m: float | None                  # above the deck top
    range_m: float | None                   # fresh rangefinder reading, None if stale/absent
    alt_above_home_m: float | None
    armed: bool
    mode: str                               # the autopilot's mode, by name
    landed_state: int
    v_uav_world: tuple[float, float] | None
    v_platform_world: tuple[float, float] | None


@dataclass(frozen=True)
class MissionOutput:
    state: State
    vz_mps: float | None                    # down velocity; None: send no velocity setpoint
    horizontal: bool                        # whether the horizontal controller runs
    requests: tuple[AutopilotRequest, ...] = ()
    events: tuple[Event, ...] = ()
    lost: bool = False


@dataclass
class _Memory:
    last_seen_t: float | None = None
    low_range_since: float | None = None
    high_error_since: float | None = None  # LANDING: since when the error has been above the limit
    ready_to_land: bool = False            # at nominal height since (re-)acquisition
    lost: bool = False
    last_request: dict[type, float] = field(default_factory=dict)


class Mission:
    def __init__(self, config: MissionConfig, control: ControlConfig, state: State = State.LANDED):
        self.config = config
        self.control = control
        self.state = state
        self.m = _Memory()

    def _go(self, state: State, events: list[Event], why: str) -> None:
        events.append(Transition(self.state, state, why))
        self.state = state
        if state != State.LANDED:
            self.m.low_range_since = None
        self.m.high_error_since = None

    def _request(self, t: float, request: AutopilotRequest) -> AutopilotRequest | None:
        last = self.m.last_request.get(type(request))
        if last is not None and t - last < self.config.request_retry_s:
            return None
        self.m.last_request[type(request)] = t
        return request

    def step(self, x: MissionInputs) -> MissionOutput:
        c, m = self.config, self.m
        started_in = self.state
        events: list[Event] = []
        requests: list[AutopilotRequest | None] = []
        if x.seen:
            m.last_seen_t = x.t
        on_deck_range = x.range_m is not None and x.range_m < c.touchdown_range_m
        lost_for = math.inf if m.last_seen_t is None else x.t - m.last_seen_t
        at_height = x.height_m is not None and abs(x.height_m - self.control.tracking_height_m) < c.tracking_height_tol_m

        if self.state == State.LANDED:
            if x.armed and x.landed_state == LANDED_ON_GROUND and Signal.TAKEOFF not in x.signals:
                requests.append(self._request(x.t, Disarm()))
            if Signal.TAKEOFF in x.signals:
                m.last_request.clear()
                m.ready_to_land = False
                self._go(State.TAKING_OFF, events, "takeoff signal")

        if self.state == State.TAKING_OFF:
            airborne = (x.landed_state in (LANDED_IN_AIR, LANDED_TAKEOFF) and x.alt_above_home_m is not None
                        and x.alt_above_home_m > c.airborne_height_m)
            if not airborne:
                if x.mode != MODE_GUIDED:
                    requests.append(self._request(x.t, SetMode(MODE_GUIDED)))
                elif not x.armed:
                    requests.append(self._request(x.t, Arm()))
                elif x.landed_state == LANDED_ON_GROUND:
                    requests.append(self._request(x.t, Takeoff(c.takeoff_altitude_m)))
                return self._out(None, False, requests, events)
            if at_height or (x.height_m is not None and x.height_m > self.control.tracking_height_m):
                if m.last_seen_t is None:
                    self._go(State.RELOCALIZING, events, "at nominal height without seeing the platform")
                else:
                    m.ready_to_land = True
                    self._go(State.TRACKING, events, "nominal height reached")
            else:
                return self._out(-self.control.climb_mps, m.last_seen_t is not None, requests, events)

        on_deck = on_deck_range or x.landed_state == LANDED_ON_GROUND    # the camera cannot see the deck it sits on
        if self.state in (State.TRACKING, State.LANDING) and lost_for > c.loss_timeout_s and not on_deck:
            self._go(State.RELOCALIZING, events, f"platform not seen for {c.loss_timeout_s:g} s")
        if self.state == State.LANDING and self._landing_error_too_large(x):
            self._go(State.RELOCALIZING, events,
                     f"error {x.measured_error_m:.2f} m > {c.landing_error_max_m:g} m below {c.landing_error_below_m:g} m")

        if self.state == State.RELOCALIZING:
            if x.seen and started_in == State.RELOCALIZING:    # seen *again*, in a later frame
                m.lost = False
                m.ready_to_land = False
                self._go(State.TRACKING, events, "platform seen again")
            else:
                ceiling = x.height_m is not None and x.height_m >= c.relocalize_ceiling_m
                if ceiling and not m.lost:
                    m.lost = True
                    events.append(PlatformLost())
                return self._out(0.0 if m.lost else -self.control.climb_mps, False, requests, events)

        if self.state == State.TRACKING:
            if at_height:
                m.ready_to_land = True
            if Signal.LAND in x.signals and m.ready_to_land:
                self._go(State.LANDING, events, "land signal")
            else:
                vz = hold_height_vz(self.control, x.height_m, self.control.tracking_height_m) if x.height_m is not None else 0.0
                return self._out(vz, True, requests, events)

        if self.state == State.LANDING:
            if Signal.ABORT in x.signals:
                m.ready_to_land = False
                self._go(State.TRACKING, events, "abort signal")
                return self._out(-self.control.climb_mps, True, requests, events)
            if self._touchdown(x):
                self._go(State.LANDED, events, "touchdown")
                m.last_request.clear()
                requests.append(self._request(x.t, Disarm()))
                return self._out(None, False, requests, events)
            rng = x.range_m if x.range_m is not None else x.height_m
            vz = landing_vz(self.control, rng) if rng is not None else self.control.descent_high_mps
            return self._out(vz, not on_deck_range, requests, events)

        return self._out(None, False, requests, events)

    def _landing_error_too_large(self, x: MissionInputs) -> bool:
        """The error trigger of section 3.1, held for landing_error_persist_s: a frame without a measurement
        neither starts nor ends the interval, a frame with a small error ends it."""
        c, m = self.config, self.m
        low = x.range_m is not None and x.range_m < c.landing_error_below_m
        if not low or (x.measured_error_m is not None and x.measured_error_m <= c.landing_error_max_m):
            m.high_error_since = None
            return False
        if x.measured_error_m is None:
            return False
        if m.high_error_since is None:
            m.high_error_since = x.t
        return x.t - m.high_error_since >= c.landing_error_persist_s

    def _touchdown(self, x: MissionInputs) -> bool:
        c, m = self.config, self.m
        if x.range_m is None or x.range_m >= c.touchdown_range_m:
            m.low_range_since = None
            return False
        if m.low_range_since is None:
            m.low_range_since = x.t
        if x.t - m.low_range_since < c.touchdown_persist_s:
            return False
        if c.touchdown_needs_landed_state and x.landed_state != LANDED_ON_GROUND:
            return False
        if x.v_uav_world is not None and x.v_platform_world is not None:
            dv = math.hypot(x.v_uav_world[0] - x.v_platform_world[0], x.v_uav_world[1] - x.v_platform_world[1])
            if dv > c.touchdown_velocity_tol_mps:
                return False
        return True

    def _out(self, vz, horizontal, requests, events) -> MissionOutput:
        return MissionOutput(self.state, vz, horizontal, tuple(r for r in requests if r is not None),
                             tuple(events), self.m.lost)

"""The mission state machine (section 3.1, Figure 2) and the automated cycle missions (section 4.2).

States LANDED, TAKING_OFF, TRACKING, LANDING, RELOCALIZING. The machine reads
what the pipeline has made of the frame (was the platform seen, how far off
it is, how high the UAV is) and the autopilot's telemetry, and decides which
vertical law applies, whether the horizontal controller runs, and what to ask
of the autopilot. It holds no clock: every call carries its time.

How the vehicle is taken off is the autopilot profile's
(`companion.core.autopilot_profile`): on ArduCopter a landed vehicle only
leaves the ground through NAV_TAKEOFF (velocity setpoints do not lift it), so
TAKING_OFF first asks for GUIDED, arming and a takeoff; on PX4 it streams a
stop until the vehicle is in OFFBOARD and armed, then climbs on setpoints.
Once airborne it climbs with velocity setpoints so that the horizontal
controller follows the platform while climbing, as the paper's TAKING_OFF does.

Final descent (config `final_descent`; the paper has none): below the
height at which the whole deck still fits in the view (computed by the
pipeline from the camera and the deck's size and turn), the camera cannot
keep the deck in sight, so losing sight of it is no longer evidence of
anything. There the loss rule gives way to a final-descent rule: the
controller keeps flying the last estimate of the deck (the Kalman filter
moves it on with its velocity), the UAV descends, and contact is expected
within the time the descent law takes from that height, plus a margin. A
view that is mostly deck-coloured counts as seeing the deck. The descent is
aborted (climb, re-localize) only on evidence: no contact in the expected
time, or the rangefinder reading the ground instead of the deck.

Contact and touchdown: the paper's test (sonar low persistently and the IMU
seeing acceleration) cannot tell a deck moving at constant speed from the
ground, and a real rangefinder cannot read the last centimetres (ArduPilot's
default minimum is 0.2 m; below it DISTANCE_SENSOR reports "closer than the
minimum"). Contact is decided from what agrees: the rangefinder at or below
its minimum or below `touchdown_range_m` (its mounting height above the
skids plus a margin), persistently, with the vertical speed near zero and the
UAV's ground speed matching the deck's estimated speed (the deck carries it;
the ground would stop it) or the altitude above home telling the deck from the
ground beside it; or the autopilot's landed state. From
contact on nothing climbs: the UAV rides the deck (the velocity it has, which
is the deck's: asking for any other makes the autopilot lean against the deck)
and presses gently down so that the autopilot's land detector (about 1 s on
ArduCopter, which refuses a MAVLink disarm before it agrees) sees the motors
at their lower limit. The touchdown is its ON_GROUND; then the mission
disarms, never forcing it, and the drone rides the deck. If the detector has
not agreed `touchdown_confirm_s` after contact, the UAV climbs off and lands
again (the attempt counts as aborted) rather than sit on a moving deck with
its motors running and nobody knowing why. So it does when the rangefinder has
read a surface that long without a contact (the UAV's speed never matched the
estimate's, which goes stale while the deck is too close to be seen), unless
the autopilot already says ON_GROUND: then the landing ends there, since a
GUIDED climb cannot lift a landed ArduCopter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from companion.core.autopilot_profile import ARDUPILOT, AutopilotProfile
from companion.core.control import ControlConfig, descent_share, hold_height_vz, landing_vz
from companion.core.requests import AutopilotRequest, Disarm, SetMode, Takeoff

# Riding in contact with the position held (touchdown_hold_position), the target is the press's distance since
# contact below the UAV, up to this many seconds of it: enough to hold the throttle at its lower limit (ArduCopter
# SITL: ON_GROUND 1.3-1.5 s after contact, against 2.1-3.3 s with velocity only and 2.9-4.6 s with the target
# level with the UAV), never a target metres under a UAV that is in the air after all.
PRESS_DISTANCE_MAX_S = 1.0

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
    relocalize_follow_s: float = 0.0       # re-localizing, keep flying at the deck's estimate this long after it
                                           # was last seen (0: stop where the deck was lost, as the paper)
    takeoff_altitude_m: float = 4.0        # NAV_TAKEOFF altitude above home (the deck)
    airborne_height_m: float = 0.3         # velocity control takes over from NAV_TAKEOFF above this
    touchdown_range_m: float = 0.15        # a reading at or below this (or the sensor's minimum) means "on the deck":
                                           # the rangefinder's height above the skids plus a margin
    touchdown_persist_s: float = 0.3
    touchdown_needs_landed_state: bool = True   # the touchdown is the autopilot's ON_GROUND after contact
    touchdown_velocity_tol_mps: float = 0.3
    touchdown_vz_max_mps: float = 0.2      # contact: vertical speed (EKF) near zero
    touchdown_press_mps: float = 0.6       # after contact, until ON_GROUND: down, so the land detector triggers
    touchdown_hold_position: bool = False  # from the final descent's start (or the ride, without one), the setpoint
                                           # also holds the vehicle's own position, on an autopilot that takes one
                                           # (AutopilotProfile.anchors_position): its position target cannot run
                                           # ahead of the carried vehicle
    gps_loss_descent_mps: float = 0.0      # the GPS lost in the air (GPS_RAW_INT without a 3D fix): land at once, at
                                           # least this fast above descent_switch_m; 0: no such rule. The real
                                           # SITL's EKF dead-reckoned 7 s, then its failsafe landed where it was
    ekf_loss_attitude_landing: bool = False  # the EKF lost in the air with the deck in view (TRACKING, LANDING): fly
                                           # attitude targets from the camera alone, in the profile's attitude mode
                                           # (ArduCopter's GUIDED_NOGPS, where its EKF failsafe takes no action), and
                                           # land at once; without it the failsafe's LAND comes down 1 s later with
                                           # no position, wherever the wind takes it (faults table: 6 m off the deck)
    touchdown_confirm_s: float = 8.0       # contact without ON_GROUND this long: climb off and land again (the
                                           # real SITL, ship at 1 m/s: ON_GROUND 2.1-4.9 s after contact)
    touchdown_range_max_m: float = 0.35    # preflight: a rangefinder minimum above this cannot tell contact
    final_descent: bool = False            # the final-descent rule below the whole-deck-in-view height
    final_contact_margin_s: float = 1.5    # contact expected within the descent law's time plus this
    final_vertical_accel_mps2: float = 0.0  # the autopilot's vertical acceleration limit (ArduCopter's WPNAV_ACCEL_Z):
                                            # the descent law's time counts it; 0: the rates are reached at once
    final_gate_wait_max_s: float = 0.0     # the deadline moves on by the time the gate holds the descent, up to
                                           # this much in all; 0: it does not
    final_ground_persist_s: float = 0.1    # the rangefinder on the ground (not the deck) this long: abort
    deck_fill_fraction: float = 0.5        # a view this much deck-coloured counts as seeing the deck
    request_retry_s: float = 1.0           # repeat an autopilot request that has not taken effect
    takeoff_retry_s: float = 5.0           # NAV_TAKEOFF's: ArduCopter's SITL spooled up 2-3 s on the deck before the
                                           # landed state left ON_GROUND, and answered a repeat once off it FAILED

    def __post_init__(self) -> None:
        if not 0.0 < self.touchdown_confirm_s < math.inf:
            raise ValueError(f"mission.touchdown_confirm_s: must be a positive number, got {self.touchdown_confirm_s!r}")
        if not 0.0 <= self.relocalize_follow_s < math.inf:
            raise ValueError(f"mission.relocalize_follow_s: must be 0 or more seconds, got {self.relocalize_follow_s!r}")
        for name in ("final_vertical_accel_mps2", "final_gate_wait_max_s"):
            if not 0.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"mission.{name}: must be 0 (off) or a positive number, got {getattr(self, name)!r}")
        for name in ("request_retry_s", "takeoff_retry_s"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"mission.{name}: must be a positive number of seconds, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Transition:
    """The mission changed state."""

    before: State
    after: State
    why: str

    def __str__(self) -> str:
        return f"{self.before.value} -> {self.after.value}: {self.why}"


@dataclass(frozen=True)
class FinalDescent:
    """LANDING went below the height where the whole deck fits in the view: the final-descent rule applies."""

    height_m: float
    contact_within_s: float

    def __str__(self) -> str:
        return f"final descent from {self.height_m:.2f} m: contact expected within {self.contact_within_s:.1f} s"


@dataclass(frozen=True)
class BackOff:
    """LANDING below the whole-deck height with the error at the hold: it climbs until the error or the view
    allows (control.descent_backoff_mps)."""

    error_m: float
    height_m: float

    def __str__(self) -> str:
        return f"backing off: error {self.error_m:.2f} m at {self.height_m:.2f} m, below the whole-deck height"


@dataclass(frozen=True)
class Contact:
    """The UAV is on the deck; the touchdown follows when the autopilot's land detector agrees."""

    def __str__(self) -> str:
        return "contact: riding the deck until the autopilot reports landed"


@dataclass(frozen=True)
class PlatformLost:
    """RELOCALIZING reached its ceiling without seeing the platform: it holds there."""

    def __str__(self) -> str:
        return "platform lost: holding at the re-localization ceiling"


@dataclass(frozen=True)
class AttitudeFlight:
    """The EKF was lost in the air: from now until the touchdown the UAV flies on attitude targets from the camera."""

    mode: str

    def __str__(self) -> str:
        return f"EKF lost: flying on the camera alone, attitude targets in {self.mode}"


Event = Transition | FinalDescent | BackOff | Contact | PlatformLost | AttitudeFlight


@dataclass(frozen=True)
class MissionInputs:
    t: float
    signals: frozenset[Signal]
    seen: bool                              # the platform was detected in this frame
    measured_error_m: float | None          # horizontal distance to the platform measured in this frame
    height_m: float | None                  # above the deck top
    range_m: float | None                   # fresh rangefinder reading, None if stale/absent
    range_min_m: float                      # the sensor's minimum: range_m at it means "or closer"
    alt_above_home_m: float | None
    armed: bool
    mode: str                               # the autopilot's mode, by name
    landed_state: int
    v_uav_world: tuple[float, float] | None
    v_platform_world: tuple[float, float] | None
    vz_uav_mps: float | None = None         # EKF vertical speed, down
    final_entry_m: float = 0.0              # the whole deck fits in the view above this height
    on_ground_reading: bool = False         # the rangefinder reads the ground beside the deck, not the deck
    on_deck_reading: bool = False           # it reads the deck, told by the altitude above home (fused height)
    gps_lost: bool = False                  # the autopilot's GPS has no 3D fix (Health.gps_problem)
    ekf_lost: bool = False                  # the EKF has no usable horizontal position, or its variances are at its
                                            # failsafe's level (Health.ekf_problem)


@dataclass(frozen=True)
class MissionOutput:
    state: State
    vz_mps: float | None                    # down velocity; None: send no velocity setpoint
    horizontal: bool                        # whether the horizontal controller runs
    ride: bool = False                      # in contact: fly the deck's velocity, no controller
    press_down_m: float = 0.0               # riding in contact: the press as a distance, touchdown_press_mps times
                                            # the time since contact, up to PRESS_DISTANCE_MAX_S of it
    final: bool = False                     # in LANDING's final descent (from its entry height to the touchdown)
    requests: tuple[AutopilotRequest, ...] = ()
    events: tuple[Event, ...] = ()
    lost: bool = False
    attitude: bool = False                  # fly attitude targets, not velocities (ekf_loss_attitude_landing)


@dataclass
class _Memory:
    last_seen_t: float | None = None
    low_range_since: float | None = None
    high_error_since: float | None = None  # LANDING: since when the error has been above the limit
    ready_to_land: bool = False            # at nominal height since (re-)acquisition
    lost: bool = False
    last_request: dict[type, float] = field(default_factory=dict)
    final_deadline: float | None = None    # in the final descent: contact expected by then
    final_waited_s: float = 0.0            # ... moved on by this much while the gate held the descent
    final_last_t: float | None = None
    ground_since: float | None = None      # final descent: the rangefinder on the ground since
    contact_t: float | None = None         # LANDING: on the deck since, waiting for the autopilot's ON_GROUND
    last_error_m: float | None = None      # the last measured horizontal error (the descent gate's)
    backing_off: bool = False              # LANDING: climbing below the whole-deck height, the error at the hold
    on_ground_since: float | None = None   # LANDED: the autopilot's ON_GROUND since
    attitude: bool = False                 # on attitude targets since the EKF was lost, until LANDED


class Mission:
    def __init__(self, config: MissionConfig, control: ControlConfig, state: State = State.LANDED,
                 profile: AutopilotProfile = ARDUPILOT):
        self.config = config
        self.control = control
        self.state = state
        self.profile = profile
        self.m = _Memory()

    def _go(self, state: State, events: list[Event], why: str) -> None:
        events.append(Transition(self.state, state, why))
        self.state = state
        if state != State.LANDED:
            self.m.low_range_since = None
        self.m.on_ground_since = None
        self.m.high_error_since = None
        self.m.final_deadline = self.m.ground_since = None
        self.m.contact_t = None
        if state == State.LANDED:
            self.m.attitude = False

    @property
    def attitude(self) -> bool:
        """Flying on attitude targets since the EKF was lost (ekf_loss_attitude_landing), until LANDED."""
        return self.m.attitude

    @property
    def in_contact(self) -> bool:
        """LANDING, on the deck since a contact, waiting for the autopilot's ON_GROUND."""
        return self.state == State.LANDING and self.m.contact_t is not None

    def _request(self, t: float, request: AutopilotRequest) -> AutopilotRequest | None:
        last = self.m.last_request.get(type(request))
        retry_s = self.config.takeoff_retry_s if isinstance(request, Takeoff) else self.config.request_retry_s
        if last is not None and t - last < retry_s:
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
        if x.measured_error_m is not None:
            m.last_error_m = x.measured_error_m
        on_deck_range = self._low_range(x)
        if self._attitude_rule(x) and not m.attitude and x.armed and self.state in (State.TRACKING, State.LANDING):
            m.attitude = True
            events.append(AttitudeFlight(self.profile.attitude_mode))
        if m.attitude and not m.lost and self.state != State.LANDED and x.mode != self.profile.attitude_mode:
            requests.append(self._request(x.t, SetMode(self.profile.attitude_mode)))
        lost_for = math.inf if m.last_seen_t is None else x.t - m.last_seen_t
        at_height = x.height_m is not None and abs(x.height_m - self.control.tracking_height_m) < c.tracking_height_tol_m

        if self.state == State.LANDED:
            on_ground = x.landed_state == LANDED_ON_GROUND
            m.on_ground_since = (m.on_ground_since if m.on_ground_since is not None else x.t) if on_ground else None
            if x.armed and on_ground and Signal.TAKEOFF not in x.signals \
                    and self.profile.may_disarm(x.t - m.on_ground_since):
                requests.append(self._request(x.t, Disarm()))
            if Signal.TAKEOFF in x.signals:
                m.last_request.clear()
                m.ready_to_land = False
                self._go(State.TAKING_OFF, events, "takeoff signal")
            elif self.profile.keep_streaming(x.mode, x.armed):
                # Armed in the companion's mode on the deck (PX4 waiting to disarm itself): the stream goes on,
                # riding the deck and pressing down, or PX4 would fly its setpoint-loss failsafe.
                return self._out(self.config.touchdown_press_mps, False, requests, events, ride=True)
            elif not x.armed and (hand_over := self.profile.let_go(x.mode, x.armed)) is not None:
                requests.append(self._request(x.t, hand_over))     # disarmed in OFFBOARD: back to AUTO.LOITER

        if self.state == State.TAKING_OFF:
            airborne = (x.landed_state in (LANDED_IN_AIR, LANDED_TAKEOFF) and x.alt_above_home_m is not None
                        and x.alt_above_home_m > c.airborne_height_m)
            if not airborne:
                request = self.profile.take_off(x.mode, x.armed, x.landed_state, c.takeoff_altitude_m)
                requests.append(self._request(x.t, request) if request is not None else None)
                if not self.profile.climbs_with_setpoints:
                    return self._out(None, False, requests, events)
                # Climbing from the deck on setpoints: a stop streams until the vehicle is ours and armed.
                ours = x.armed and self.profile.in_control(x.mode)
                return self._out(-self.control.climb_mps if ours else 0.0, False, requests, events)
            if at_height or (x.height_m is not None and x.height_m > self.control.tracking_height_m):
                if m.last_seen_t is None:
                    self._go(State.RELOCALIZING, events, "at nominal height without seeing the platform")
                else:
                    m.ready_to_land = True
                    self._go(State.TRACKING, events, "nominal height reached")
            else:
                # Following the deck once seen, or once estimated (prediction.ride_deck: from the ride on it).
                follow = m.last_seen_t is not None or x.v_platform_world is not None
                return self._out(-self.control.climb_mps, follow, requests, events)

        on_deck = on_deck_range or x.landed_state == LANDED_ON_GROUND    # the camera cannot see the deck it sits on
        backing_off = self.state == State.LANDING and self._backs_off(x)
        if backing_off and not m.backing_off:
            events.append(BackOff(m.last_error_m, x.height_m))
        m.backing_off = backing_off
        final = self.state == State.LANDING and self._final_descent(x, events)
        if self.state in (State.TRACKING, State.LANDING) and lost_for > c.loss_timeout_s and not on_deck \
                and not final:
            self._go(State.RELOCALIZING, events, f"platform not seen for {c.loss_timeout_s:g} s")
        # The error rule's climb is the back-off's, which keeps the controller on: only one of them acts.
        if self.state == State.LANDING and not final and not backing_off and self._landing_error_too_large(x):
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
                land = self.profile.hold_mode("LAND")
                if m.lost and m.attitude and x.mode != land:
                    # No deck and no position: nothing to hold on to, so the autopilot's LAND (without a position).
                    requests.append(self._request(x.t, SetMode(land)))
                # A deck lost at speed runs out of the view of a UAV that stops: the climb follows its estimate
                # for a while (dead reckoning), which keeps it below the camera for a short loss.
                follow = (not m.lost and m.last_seen_t is not None and x.v_platform_world is not None
                          and x.t - m.last_seen_t <= c.relocalize_follow_s)
                return self._out(0.0 if m.lost else -self.control.climb_mps, follow, requests, events)

        if self.state == State.TRACKING:
            if at_height:
                m.ready_to_land = True
            if Signal.LAND in x.signals and m.ready_to_land:
                self._go(State.LANDING, events, "land signal")
            elif self._gps_rule(x) and m.ready_to_land:
                self._go(State.LANDING, events, "GPS lost: landing now, before the EKF failsafe lands elsewhere")
            elif m.attitude and x.ekf_lost and m.ready_to_land:
                self._go(State.LANDING, events, "EKF lost: landing now, on the camera alone")
            else:
                vz = hold_height_vz(self.control, x.height_m, self.control.tracking_height_m) if x.height_m is not None else 0.0
                return self._out(vz, True, requests, events)

        if self.state == State.LANDING:
            if not x.armed and x.landed_state == LANDED_ON_GROUND:
                # Down and disarmed by the autopilot itself (DISARM_DELAY, a failsafe) before the mission saw the
                # touchdown: nothing can fly it now, so the landing is over.
                self._go(State.LANDED, events, "the autopilot reports landed and disarmed")
                m.last_request.clear()
                return self._out(None, False, requests, events)
            if Signal.ABORT in x.signals:
                m.ready_to_land = False
                self._go(State.TRACKING, events, "abort signal")
                return self._out(-self.control.climb_mps, True, requests, events)
            # Backing off, a touch is the deck's edge coming up under a UAV off its centre: not a landing.
            if self._contact(x) and m.contact_t is None and not backing_off:
                m.contact_t = x.t
                events.append(Contact())
            if m.contact_t is None and m.low_range_since is not None and \
                    x.t - m.low_range_since >= c.touchdown_confirm_s:
                if x.landed_state == LANDED_ON_GROUND:
                    # The autopilot has landed where the checks could not tell: a climb in GUIDED cannot lift it
                    # off now (ArduCopter takes off only on NAV_TAKEOFF), so the landing ends here.
                    m.contact_t = x.t
                    events.append(Contact())
                else:
                    m.ready_to_land = False
                    self._go(State.TRACKING, events, f"the rangefinder on a surface for {c.touchdown_confirm_s:g} s "
                                                     "without a contact: climbing off to land again")
                    return self._out(-self.control.climb_mps, True, requests, events)
            if m.contact_t is not None:
                if c.touchdown_needs_landed_state and x.landed_state != LANDED_ON_GROUND \
                        and not self._land_detector_blind(x):
                    if x.t - m.contact_t < c.touchdown_confirm_s:
                        press_s = min(x.t - m.contact_t, PRESS_DISTANCE_MAX_S)
                        return self._out(c.touchdown_press_mps, False, requests, events, ride=True,
                                         press_down_m=c.touchdown_press_mps * press_s)
                    # The land detector has not agreed (on a moving deck something resets its count): rather than
                    # wait on the deck for ever with the motors running, climb off and land again.
                    m.ready_to_land = False
                    self._go(State.TRACKING, events, f"no ON_GROUND {c.touchdown_confirm_s:g} s after contact: "
                                                     "climbing off to land again")
                    return self._out(-self.control.climb_mps, True, requests, events)
                self._go(State.LANDED, events, "touchdown")
                m.last_request.clear()
                if self.profile.may_disarm(0.0):
                    requests.append(self._request(x.t, Disarm()))
                    return self._out(None, False, requests, events)
                # PX4 disarms itself COM_DISARM_LAND after its ON_GROUND: ride the deck until then.
                return self._out(c.touchdown_press_mps, False, requests, events, ride=True)
            rng = x.range_m if x.range_m is not None else x.height_m
            # The rate waits for the horizontal error, in the final descent too (its deadline then climbs off:
            # a deck speeding up under the final 2 m/s ran the UAV over its edge onto the ground).
            vz = landing_vz(self.control, rng if rng is not None else math.inf, m.last_error_m)
            if self._gps_rule(x) and (rng is None or rng > self.control.descent_switch_m):
                # The dead reckoning's seconds are short: the paper's 0.3 m/s takes 11 s from 4 m. The gate stays.
                vz = max(vz, c.gps_loss_descent_mps * descent_share(self.control, m.last_error_m))
            if backing_off:
                vz = -self.control.descent_backoff_mps
            # The rangefinder reads the deck, contact not yet confirmed: ride (a stop would brake against the
            # deck: on the real SITL the 0.3 s of zero velocity left a 12 degree lean request winding up).
            return self._out(vz, not on_deck_range, requests, events, ride=on_deck_range)

        return self._out(None, False, requests, events)

    def _attitude_rule(self, x: MissionInputs) -> bool:
        return x.ekf_lost and self.config.ekf_loss_attitude_landing and self.profile.attitude_mode is not None

    def _gps_rule(self, x: MissionInputs) -> bool:
        return x.gps_lost and self.config.gps_loss_descent_mps > 0.0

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

    def _low_range(self, x: MissionInputs) -> bool:
        """The rangefinder at or below its minimum, or below the touchdown reading."""
        return x.range_m is not None and x.range_m <= max(self.config.touchdown_range_m, x.range_min_m) + 1e-6

    def _contact(self, x: MissionInputs) -> bool:
        """On the deck: the rangefinder low persistently, or the autopilot's landed state, while the UAV neither
        descends nor moves against the deck (on the ground beside it, it would stand still)."""
        c, m = self.config, self.m
        if not self._low_range(x):
            m.low_range_since = None
        elif m.low_range_since is None:
            m.low_range_since = x.t
        low = m.low_range_since is not None and x.t - m.low_range_since >= c.touchdown_persist_s
        if not low and x.landed_state != LANDED_ON_GROUND:
            return False
        if x.vz_uav_mps is not None and abs(x.vz_uav_mps) > c.touchdown_vz_max_mps:
            return False
        if x.on_deck_reading:
            # The altitude above home says the surface is the deck (the ground is platform_height_m lower): the
            # estimate's speed may be stale (the square's corner: the deck stopped to turn 9 s while the estimate,
            # unseen this close, kept its 1 m/s) and is not needed.
            return True
        if x.v_uav_world is not None and x.v_platform_world is not None:
            # Speeds, not velocities: the ground stops the UAV, the deck carries it at its speed; the estimate's
            # direction goes stale unseen on a turning deck (real SITL, ship at 1 m/s: a contact refused for 76 s
            # while ArduCopter reported ON_GROUND and disarmed).
            dv = abs(math.hypot(*x.v_uav_world[:2]) - math.hypot(*x.v_platform_world[:2]))
            if dv > c.touchdown_velocity_tol_mps:
                return False
        return True

    def _land_detector_blind(self, x: MissionInputs) -> bool:
        """The deck moves faster than the autopilot's land detector allows (PX4's LNDMC_XY_VEL_MAX): it will
        never say landed, so the touchdown is the contact alone."""
        v = x.v_platform_world
        return v is not None and math.hypot(v[0], v[1]) >= self.profile.land_detector_max_xy_mps

    def _backs_off(self, x: MissionInputs) -> bool:
        """In LANDING, before contact: whether the error holds the descent below the whole-deck height, where the
        landing climbs instead (control.descent_backoff_mps); it starts only above descent_backoff_above_m."""
        k = self.control
        if k.descent_backoff_mps == 0.0 or self.m.contact_t is not None or x.height_m is None:
            return False
        if not self.m.backing_off and x.height_m < k.descent_backoff_above_m:
            return False
        return x.height_m < x.final_entry_m and descent_share(k, self.m.last_error_m) == 0.0

    def _final_descent(self, x: MissionInputs, events: list[Event]) -> bool:
        """In LANDING: whether the final-descent rule applies now (entering it at the entry height); aborts it
        (to RELOCALIZING) on evidence: no contact in time, or the rangefinder reading the ground. Backing off, the
        rule's loss exemption holds (the deck is clipped below the whole-deck height) and its deadline and ground
        check are dropped: the climb is what they would ask for, and the descent commits again afterwards."""
        c, m = self.config, self.m
        if not c.final_descent or m.contact_t is not None:
            return m.contact_t is not None
        if m.backing_off:
            m.final_deadline = m.ground_since = None
            return True
        if m.final_deadline is None:
            if x.height_m is None or x.height_m > x.final_entry_m:
                return False
            if descent_share(self.control, m.last_error_m) < 1.0:
                return False    # not committed while off the centre: the gated descent holds above it
            within = self._descent_time_s(x.height_m) + c.final_contact_margin_s
            m.final_deadline, m.final_waited_s = x.t + within, 0.0
            events.append(FinalDescent(x.height_m, within))
        elif c.final_gate_wait_max_s > 0.0 and m.final_last_t is not None:
            # The gate slowed the descent (the share of the rate it withheld, over this frame): contact comes
            # that much later.
            held = (1.0 - descent_share(self.control, m.last_error_m)) * max(x.t - m.final_last_t, 0.0)
            held = min(held, c.final_gate_wait_max_s - m.final_waited_s)
            m.final_deadline += held
            m.final_waited_s += held
        m.final_last_t = x.t
        if x.on_ground_reading:
            m.ground_since = x.t if m.ground_since is None else m.ground_since
        else:
            m.ground_since = None
        if m.ground_since is not None and x.t - m.ground_since >= c.final_ground_persist_s:
            self._go(State.RELOCALIZING, events, "final descent: the rangefinder reads the ground, not the deck")
            return False
        if x.t > m.final_deadline and not self._low_range(x):
            self._go(State.RELOCALIZING, events, "final descent: no contact in the expected time")
            return False
        return True

    def _descent_time_s(self, height_m: float) -> float:
        """How long the landing law (section 3.3.1) takes from height_m to the deck: the slow rate above
        descent_switch_m, the fast one below, reached from the slow one at final_vertical_accel_mps2 (if set)."""
        k, a = self.control, self.config.final_vertical_accel_mps2
        slow = max(0.0, height_m - k.descent_switch_m)
        fast = height_m - slow
        v0, v1 = k.descent_high_mps, k.descent_low_mps
        if a <= 0.0 or v1 <= v0:
            return slow / v0 + fast / v1
        speeding_up = (v1 * v1 - v0 * v0) / (2.0 * a)      # the distance it takes to reach the fast rate
        if fast <= speeding_up:
            return slow / v0 + (math.sqrt(v0 * v0 + 2.0 * a * fast) - v0) / a
        return slow / v0 + (v1 - v0) / a + (fast - speeding_up) / v1

    def _out(self, vz, horizontal, requests, events, ride: bool = False, press_down_m: float = 0.0) -> MissionOutput:
        final = self.state == State.LANDING and (self.m.final_deadline is not None or self.m.contact_t is not None)
        return MissionOutput(self.state, vz, horizontal, ride, press_down_m, final,
                             tuple(r for r in requests if r is not None), tuple(events), self.m.lost, self.m.attitude)

"""One step per camera frame: observation in, command out (DESIGN.md "Data flow").

frame -> detect -> height and geometry -> measurement (level and world) ->
predict (Kalman filter) -> target relative to the UAV -> height-adaptive PI
-> level-frame velocity; the mission state machine decides which law
applies and what to ask of the autopilot. Pure: time, frames and telemetry
come in with the observation; nothing here reads a clock, a socket or a file.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from companion.core.control import AttitudeLaw, HeightAdaptivePI, climb_thrust, limit_length
from companion.core.detection import Detection, DetectionConfig, PlatformDetector, box_around
from companion.core.geometry import Geometry, whole_deck_fits_below_m, world_to_level
from companion.core.height import HeightEstimate, height_above_deck
from companion.core.markers import FusedDetector, MarkerDetector
from companion.core.measurement import Measurement, horizontal_error, measure
from companion.core.mission import LANDED_ON_GROUND, Event, Mission, MissionInputs, Signal, State
from companion.core.prediction import PlatformEstimate, PlatformPredictor, PredictionConfig
from companion.core.autopilot_profile import ARDUPILOT, AutopilotProfile
from companion.core.config import CoreConfig
from companion.core.requests import AutopilotRequest


@dataclass(frozen=True)
class Telemetry:
    """What the autopilot reported, paired with the frame's time by the shell."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    p_local: tuple[float, float, float] | None = None    # LOCAL_POSITION_NED (None: no world frame)
    v_local: tuple[float, float, float] | None = None
    range_m: float | None = None                          # DISTANCE_SENSOR, latest reading
    range_age_s: float = math.inf
    range_min_m: float = 0.0                              # DISTANCE_SENSOR min_distance: range_m at it means "or closer"
    alt_above_home_m: float | None = None                 # home.z - local.z (home is on the deck)
    armed: bool = False
    mode: str = ""                                        # the autopilot's mode name (its profile names custom_mode)
    landed_state: int = 0                                 # MAV_LANDED_STATE


@dataclass(frozen=True)
class Observation:
    t: float                                              # on the autopilot's timeline, s
    telemetry: Telemetry
    frame: np.ndarray | None = None                       # BGR; or give the detection instead
    detection: Detection | None = None
    signals: frozenset[Signal] = frozenset()
    latency_s: float = 0.0                                # the frame's age when this step's command leaves
    gps_lost: bool = False                                # the autopilot's GPS has no 3D fix
    ekf_lost: bool = False                                # the EKF has no usable horizontal position (or is at its
                                                          # failsafe's variances)


@dataclass(frozen=True)
class Anchor:
    """What a setpoint holds besides its velocity (mission.touchdown_hold_position): a position, as an offset from
    the vehicle's own when the setpoint arrives (forward, right, down m: ArduCopter's BODY_NED position)."""

    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class AttitudeSetpoint:
    """An attitude target (mission.ekf_loss_attitude_landing): the lean (rad; the level frame's roll and pitch)
    and heading, and the thrust as ArduCopter's GUIDED_NOGPS reads it, a climb rate (control.climb_thrust)."""

    roll: float
    pitch: float
    yaw: float
    thrust: float


@dataclass(frozen=True)
class Command:
    t: float
    state: State
    v_level: tuple[float, float, float] | None            # forward, right, down (m/s); None: send nothing
    yaw_rate: float = 0.0
    requests: tuple[AutopilotRequest, ...] = ()
    events: tuple[Event, ...] = ()
    lost: bool = False
    detection: Detection | None = None
    measurement: Measurement | None = None
    estimate: PlatformEstimate | None = None
    error_level: tuple[float, float] | None = None        # what the controller acted on (fwd, right)
    height: HeightEstimate | None = None
    anchor: Anchor | None = None  # v_level also holds a position (a position+velocity target,
                                  # mission.touchdown_hold_position); None: velocity only
    attitude: AttitudeSetpoint | None = None   # fly this instead of a velocity (v_level is None then)


LANDED_UNKNOWN = 0          # MAV_LANDED_STATE_UNDEFINED: no EXTENDED_SYS_STATE yet
AIRBORNE_ALT_M = 0.5        # armed, landed state unknown, this high above home: in the air


def initial_state(telemetry: Telemetry) -> State:
    """The state a core started at this telemetry begins in (a start, restart or reconnect in flight, or a
    replay): in the air it must find the platform first, RELOCALIZING, which becomes TRACKING at the first
    frame that shows it; otherwise LANDED. Never LANDED for a vehicle in the air: in the air is armed and a
    landed state other than ON_GROUND, or, with the landed state unknown, higher than AIRBORNE_ALT_M."""
    if not telemetry.armed:
        return State.LANDED
    if telemetry.landed_state == LANDED_UNKNOWN:
        high = telemetry.alt_above_home_m is not None and telemetry.alt_above_home_m > AIRBORNE_ALT_M
        return State.RELOCALIZING if high else State.LANDED
    return State.RELOCALIZING if telemetry.landed_state != LANDED_ON_GROUND else State.LANDED


class Pipeline:
    def __init__(self, config: CoreConfig | None = None, state: State = State.LANDED,
                 profile: AutopilotProfile = ARDUPILOT):
        self.config = config = config or CoreConfig()
        self.colour = PlatformDetector(config.detection, lens=config.camera.lens())
        self.detector = _detector(config, self.colour)
        self.geometry = Geometry(config.camera)
        self.predictor = PlatformPredictor(config.prediction)
        self.controller = HeightAdaptivePI(config.control)
        self.attitude_law = AttitudeLaw(config.control)
        # The deck relative to the UAV in the level frame, from the camera alone: the attitude law's position and
        # rate when the EKF is lost. The relative acceleration is the UAV's own lean (about 2 m/s^2 at most).
        self.relative = PlatformPredictor(PredictionConfig(q_model="white_noise", q=1.0, r=RELATIVE_R_M2,
                                                           path_time_s=0.0, target_index=0,
                                                           initial_velocity_var=0.25))
        self._attitude_yaw: float | None = None     # the heading held on attitude targets
        self.mission = Mission(config.mission, config.control, state, profile)
        self._holds_position = config.mission.touchdown_hold_position and profile.anchors_position
        self._t_prev: float | None = None
        self._last_measurement: Measurement | None = None
        # The final descent's entry height: where the whole deck stops fitting in the view (section 3.3.1),
        # for the deck as last measured (its turn and offset in the level frame, the UAV's attitude); until
        # a measurement in LANDING, the deck centred and turned 45 degrees, the highest.
        self._final_entry_m = whole_deck_fits_below_m(config.camera, config.platform_size_m, math.pi / 4) \
            if config.mission.final_descent else 0.0
        self._search_box: tuple[float, float, float, float] | None = None     # where to look for the deck first
        self._last_local: tuple[float, tuple[float, float, float]] | None = None   # (t, p_local) of the last step
        self._deck_offset: tuple[float, float] | None = None    # on the deck: the deck centre minus the UAV

    @property
    def state(self) -> State:
        return self.mission.state

    def step(self, obs: Observation) -> Command:
        if self.mission.attitude:
            # On attitude targets since the EKF was lost: its local frame is gone (ArduCopter's SITL stopped sending
            # LOCAL_POSITION_NED, and the last one stood), so nothing here may use it: the height is the
            # rangefinder's, the deck's place the camera's, and contact needs no speeds (they were stale and refused
            # one for 8 s on the real SITL).
            obs = dataclasses.replace(obs, telemetry=dataclasses.replace(obs.telemetry, p_local=None, v_local=None,
                                                                         alt_above_home_m=None))
        c, tel = self.config, obs.telemetry
        dt = 0.0 if self._t_prev is None else max(obs.t - self._t_prev, 0.0)
        self._t_prev = obs.t
        height = height_above_deck(c.height, tel.range_m, tel.range_age_s, tel.roll, tel.pitch, tel.alt_above_home_m,
                                   tel.range_min_m)
        jump = self._frame_jump(obs.t, tel)
        if jump is not None:
            self.predictor.shift(*jump)

        self._ride_estimate(obs.t, tel)

        detection = obs.detection
        if detection is None and obs.frame is not None:
            expected = self.geometry.expected_area_px(height.height_m, c.platform_size_m) if height else None
            detection = self.detector.detect(obs.frame, expected_area_px=expected, search_box=self._search_box)
            if c.detection.track_roi:
                self._search_box = _next_search_box(c.detection, detection, self._search_box)

        if detection is not None and detection.deck_cam_m is not None and (height is None or height.source != "deck"):
            # No rangefinder reading of the deck (none, stale, or the ground beside it): the tags' own range.
            height = HeightEstimate(self.geometry.height_of(detection.deck_cam_m, tel.roll, tel.pitch), "marker")
        measurement = None
        if detection is not None and height is not None:
            measurement = measure(c.measurement, self.geometry, obs.t, detection, c.platform_size_m,
                                  height.height_m, tel.roll, tel.pitch, tel.yaw, tel.p_local)
        reacquired = self.state == State.RELOCALIZING and detection is not None
        seen = detection is not None
        if c.mission.final_descent and self.state == State.LANDING:
            if measurement is not None and not detection.clipped:
                self._final_entry_m = whole_deck_fits_below_m(c.camera, c.platform_size_m, _deck_turn_rad(detection),
                                                              measurement.p_level[:2], tel.roll, tel.pitch)
            elif detection is not None and detection.clipped and height is not None:
                self._final_entry_m = max(self._final_entry_m, height.height_m)    # seen not to fit any more
            elif detection is None and obs.frame is not None:
                seen = self.colour.red_fraction(obs.frame) >= c.mission.deck_fill_fraction   # the deck fills the view
        if measurement is not None:
            self._last_measurement = measurement
            if c.prediction.enabled and measurement.p_world is not None:
                if reacquired and c.prediction.reset_after_s > 0:
                    self.predictor.reset()
                self.predictor.update(obs.t, measurement.p_world)
        estimate = self.predictor.estimate(obs.t) if c.prediction.enabled and tel.p_local is not None else None

        fresh_range = tel.range_m if tel.range_age_s <= c.height.rangefinder_max_age_s else None
        v_platform = estimate.v_world if estimate is not None else None
        out = self.mission.step(MissionInputs(
            t=obs.t, signals=obs.signals, seen=seen,
            measured_error_m=horizontal_error(measurement.p_level) if measurement is not None else None,
            height_m=height.height_m if height else None, range_m=fresh_range, range_min_m=tel.range_min_m,
            alt_above_home_m=tel.alt_above_home_m, armed=tel.armed, mode=tel.mode,
            landed_state=tel.landed_state,
            v_uav_world=tel.v_local[:2] if tel.v_local is not None else None, v_platform_world=v_platform,
            vz_uav_mps=tel.v_local[2] if tel.v_local is not None else None,
            final_entry_m=self._final_entry_m,
            on_ground_reading=height is not None and height.source == "ground",
            on_deck_reading=height is not None and height.by_altitude and height.source == "deck",
            gps_lost=obs.gps_lost, ekf_lost=obs.ekf_lost,
        ))
        if out.attitude:
            return self._attitude_command(obs, out, dt, detection, measurement, estimate, height)
        self._attitude_yaw = None

        error = self._target_error(estimate, tel) if out.horizontal else None
        if (out.state == State.RELOCALIZING and not out.horizontal) or out.state == State.LANDED or out.vz_mps is None:
            self.controller.reset()
        v_level = anchor = None
        if out.vz_mps is not None:
            fwd = right = 0.0
            if out.ride:
                # On the deck: the velocity the deck gives the UAV, in the level frame. Its own velocity is that
                # (the deck carries it); the estimate goes stale unseen and, on a turning deck, winds ArduCopter's
                # position target away until it asks for ANGLE_MAX and never detects the landing.
                v_ride = tel.v_local if tel.v_local is not None else v_platform
                if v_ride is not None:
                    fwd, right, _ = world_to_level(np.array([v_ride[0], v_ride[1], 0.0]), tel.yaw)
                    fwd, right = float(fwd), float(right)
            elif error is not None:
                z = height.height_m if height else c.control.tracking_height_m
                fwd, right = self.controller.step(error, z, dt)
                if c.control.feed_forward and v_platform is not None:
                    # The deck's velocity when this command takes effect: the frame's age, the link, the vehicle.
                    lead = obs.latency_s + c.control.lead_link_s + c.control.lead_response_s
                    v_ff = estimate.velocity_after(lead)
                    ff = world_to_level(np.array([v_ff[0], v_ff[1], 0.0]), tel.yaw)
                    fwd, right = limit_length(fwd + float(ff[0]), right + float(ff[1]), c.control.v_max_mps)
            v_level = (fwd, right, out.vz_mps)
            if self._holds_position and (out.ride or out.final):
                # From the final descent's start, not the contact: the change of GUIDED submode sets ArduCopter's
                # velocity integrator to the acceleration it demands at that moment (init_NE_controller), and in
                # the contact's transient that was up to 15 degrees of lean, held on the deck for good.
                anchor = Anchor((0.0, 0.0, out.press_down_m))
        yaw_rate = self._yaw_rate(detection, height, tel) if v_level is not None and out.horizontal else 0.0
        return Command(obs.t, out.state, v_level, yaw_rate, out.requests, out.events, out.lost, detection,
                       measurement, estimate, error, height, anchor)

    def _attitude_command(self, obs: Observation, out, dt: float, detection: Detection | None,
                          measurement: Measurement | None, estimate: PlatformEstimate | None,
                          height: HeightEstimate | None) -> Command:
        """The mission flies on attitude targets (the EKF lost): the lean from the deck's place and rate relative
        to the UAV (camera only), level while it is not in view or in contact, at the heading it had when this
        began; the vertical law's rate as GUIDED_NOGPS's thrust."""
        c, tel = self.config, obs.telemetry
        self.controller.reset()
        if self._attitude_yaw is None:
            self._attitude_yaw = tel.yaw
            self.relative.reset()
            self.attitude_law.reset()
        if measurement is not None:
            self.relative.update(obs.t, measurement.p_level[:2])
        relative = self.relative.estimate(obs.t)
        # Seen lately; or in the final descent, where the deck is too close to be seen whole: its estimate moved on.
        usable = relative is not None and (obs.t - self.relative.t_last <= c.mission.loss_timeout_s or out.final)
        roll = pitch = 0.0
        if out.horizontal and not out.ride and usable:
            roll, pitch = self.attitude_law.step(relative.p_world, relative.v_world, dt)
        else:
            self.attitude_law.reset()
        attitude = None
        if out.vz_mps is not None:
            attitude = AttitudeSetpoint(roll, pitch, self._attitude_yaw, climb_thrust(c.control, out.vz_mps))
        error = relative.p_world if usable and out.horizontal else None
        return Command(obs.t, out.state, None, 0.0, out.requests, out.events, out.lost, detection, measurement,
                       estimate, error, height, attitude=attitude)

    def _ride_estimate(self, t: float, tel: Telemetry) -> None:
        """On the deck (from the contact, landed, or taking off and still ON_GROUND: ArduCopter's land_complete) the
        camera sees only red, but the UAV moves with the deck: its own position, at the offset it touched down with,
        is the deck's. So the estimate keeps the deck's velocity for the takeoff, instead of going stale on the deck
        and starting again from rest at the first sighting in the climb (4 m/s line: the deck left the view and was
        lost). From the contact, not the ON_GROUND 2-7 s later: extrapolated along a straight line that long, the
        estimate of a deck on a 1.5 m/s, 0.15 rad/s circle was 1.5 m off when the ride began, its measurements
        were gated out in the climb, and it restarted from rest (the deck left the view for 36 s)."""
        c = self.config
        on_deck = (self.state == State.LANDED or self.mission.in_contact
                   or (self.state == State.TAKING_OFF and tel.landed_state == LANDED_ON_GROUND))
        if not (on_deck and c.prediction.enabled and c.prediction.ride_deck and tel.p_local is not None):
            self._deck_offset = None
            return
        if self._deck_offset is None:
            estimate = self.predictor.estimate(t)
            self._deck_offset = (0.0, 0.0) if estimate is None else (estimate.p_world[0] - tel.p_local[0],
                                                                     estimate.p_world[1] - tel.p_local[1])
        self.predictor.update(t, (tel.p_local[0] + self._deck_offset[0], tel.p_local[1] + self._deck_offset[1]))

    def _frame_jump(self, t: float, tel: Telemetry) -> tuple[float, float] | None:
        """How far the local position stepped since the last step beyond what its velocity explains, if more
        than prediction.frame_jump_m: the EKF's frame moved (a GPS glitch followed, or a reset)."""
        limit, last = self.config.prediction.frame_jump_m, self._last_local
        self._last_local = (t, tel.p_local) if tel.p_local is not None else None
        if limit <= 0 or last is None or tel.p_local is None or tel.v_local is None:
            return None
        dt = max(t - last[0], 0.0)
        d_north = tel.p_local[0] - last[1][0] - tel.v_local[0] * dt
        d_east = tel.p_local[1] - last[1][1] - tel.v_local[1] * dt
        return (d_north, d_east) if math.hypot(d_north, d_east) > limit else None

    def _yaw_rate(self, detection: Detection | None, height: HeightEstimate | None, tel: Telemetry) -> float:
        """Heading alignment: towards the nearest side of the deck, from its tags (else its outline)."""
        c = self.config.control
        if not c.align_heading or detection is None or detection.clipped or height is None:
            return 0.0
        ahead = detection.forward_px if detection.forward_px is not None else detection.corners_px[1]
        behind = detection.centroid_px if detection.forward_px is not None else detection.corners_px[0]
        try:
            heading = self.geometry.heading_of(behind, ahead, height.height_m, tel.roll, tel.pitch)
        except ValueError:
            return 0.0
        quarter = math.pi / 2
        error = (heading + quarter / 2) % quarter - quarter / 2          # a square deck: its nearest side
        return max(-c.yaw_rate_max_radps, min(c.yaw_rate_max_radps, c.yaw_gain_per_s * error))

    def _target_error(self, estimate: PlatformEstimate | None, tel: Telemetry) -> tuple[float, float] | None:
        """The platform (predicted, section 3.3.2, or as last measured) relative to the UAV, level frame."""
        if estimate is not None:
            d = np.array([estimate.target_world[0] - tel.p_local[0], estimate.target_world[1] - tel.p_local[1], 0.0])
            e = world_to_level(d, tel.yaw)                                  # eq. 9
            return float(e[0]), float(e[1])
        m = self._last_measurement
        if m is None or m.t < self._t_prev - self.config.mission.loss_timeout_s:
            return None
        return m.p_level[0], m.p_level[1]


def _detector(config: CoreConfig, colour: PlatformDetector):
    """The deck detector detection.mode asks for: colour (the paper's), the tags, or both (companion.core.markers)."""
    if config.detection.mode == "colour":
        return colour
    tags = MarkerDetector(config.markers, config.camera, config.platform_size_m)
    return tags if config.detection.mode == "marker" else FusedDetector(colour, tags)


def _deck_turn_rad(detection: Detection) -> float:
    """How far the deck's square is turned in the image, 0..pi/2 (its first side's direction): a square
    looks the same turned by a quarter, and the image's axes are the body's for a downward camera."""
    (u0, v0), (u1, v1) = detection.corners_px[0], detection.corners_px[1]
    return math.atan2(v1 - v0, u1 - u0) % (math.pi / 2)


def _next_search_box(config: DetectionConfig, detection: Detection | None,
                     box: tuple[float, float, float, float] | None) -> tuple[float, float, float, float] | None:
    """Around a whole detection, grown by roi_grow of its size; after a miss the last box twice as large
    (the detector searches the whole frame when the box does not help), until it is larger than any frame
    (doubling on would overflow to inf after some 1000 misses); after a clipped one, none."""
    if detection is not None and not detection.clipped:
        return box_around(detection, config.roi_grow, config.roi_margin_px)
    if detection is None and box is not None:
        cu, cv, hu, hv = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, box[2] - box[0], box[3] - box[1]
        return (cu - hu, cv - hv, cu + hu, cv + hv) if max(hu, hv) < _MAX_SEARCH_BOX_PX else None
    return None


_MAX_SEARCH_BOX_PX = 1e5
RELATIVE_R_M2 = 0.03 ** 2     # the camera's measurement of the deck's place: a few centimetres at 4 m


"""The flight service's rules, pure: one object that decides, at each step, what the companion does.

`Supervisor.step` takes what the shell knows at that moment (the telemetry
paired with the frame, the frame, the health of the link, camera and sensors,
the operator commands that came in) and returns a `Decision`: the velocity
setpoint to stream (or none), the requests for the autopilot, the
acknowledgements of the operator commands with their reasons, and the
status texts for the ground station. It runs the pipeline itself. The
flight service (`companion.app`) carries out its decisions over MAVLink; the
lockstep harness (`sitl_mock.lab.harness`) carries them out on the simulated
autopilot, so a campaign flies the very rules that fly the drone.

Who is in control: the companion commands the vehicle only between an
accepted takeoff and the touchdown, and only while the autopilot is in
its profile's control mode (GUIDED on ArduPilot, OFFBOARD on PX4, which it
enters only once the setpoint stream has run: `AutopilotProfile`). Any other mode is the pilot's (or a failsafe's): setpoints stop at
once and the supervisor waits, suspended, for a new takeoff signal, which
resumes the mission from the air (re-localizing first). A release, for any
reason, lasts until that signal: a GUIDED heartbeat that arrives after it is
stale news, not an invitation. On PX4 a release in OFFBOARD keeps a stop
streaming until the heartbeat shows the hold: a lapse there is PX4's RTL.

Safe state: whenever it gives up control in flight for its own reasons (the
camera stopped, the battery is low with the platform out of view, the service
is stopping) it asks for `SafetySettings.hold_mode` (BRAKE by default, never
RTL: the autopilot's home is where the vehicle armed, and the platform has moved
on since), as the profile names it (AUTO.LOITER on PX4).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.core.autopilot_profile import ARDUPILOT, AutopilotProfile
from companion.core.config import CoreConfig, require_positive
from companion.core.cycle_mission import CycleMission
from companion.core.mission import LANDED_ON_GROUND, PlatformLost, Signal, State, Transition
from companion.core.pipeline import Anchor, AttitudeSetpoint, Command, Observation, Pipeline, Telemetry, initial_state
from companion.core.requests import AutopilotRequest, Disarm, SetMode

# Modes the companion may leave the vehicle in when it stops commanding. RTL is not among them: ArduCopter's
# home is where the vehicle armed, and the platform has moved on since (a real hazard on a moving deck).
HOLD_MODES = ("BRAKE", "LOITER", "LAND")


@dataclass(frozen=True)
class SafetySettings:
    hold_mode: str = "BRAKE"                  # the safe state: BRAKE, LOITER or LAND (never RTL)
    camera_hold_after_s: float = 3.0          # no frames for this long in flight: hold and report
    battery_low_pct: float = 20.0             # at or below: land on the platform if in view, else hold
    # Before a takeoff: what must be fresh (autopilot seconds).
    max_heartbeat_age_s: float = 2.0
    max_position_age_s: float = 0.5           # LOCAL_POSITION_NED: the EKF's world frame
    max_range_age_s: float = 1.0              # DISTANCE_SENSOR
    max_frame_age_s: float = 0.5
    max_status_age_s: float = 3.0             # EKF_STATUS_REPORT, GPS_RAW_INT once reported (asked for at 5, 2 Hz)
    # Who may send takeoff, land and abort: MAVLink (system, component) ids; by default a ground station's
    # (255, 190), as `companion signal` sends. A filter against accidents, not security: anyone can claim 255.
    operator_system_ids: tuple[int, ...] = (255,)
    operator_component_ids: tuple[int, ...] = (190,)

    def __post_init__(self) -> None:
        if self.hold_mode not in HOLD_MODES:
            raise ValueError(f"hold_mode: {self.hold_mode!r} is not one of {', '.join(HOLD_MODES)} "
                             "(RTL would fly to where the vehicle armed, not to the platform)")
        if not 0.0 <= self.battery_low_pct < 100.0:
            raise ValueError(f"battery_low_pct: must be 0..100, got {self.battery_low_pct}")
        for name in ("operator_system_ids", "operator_component_ids"):
            ids = getattr(self, name)
            if not ids or not all(float(i).is_integer() and 1 <= i <= 255 for i in ids):
                raise ValueError(f"{name}: must be a non-empty list of MAVLink ids 1..255, got {list(ids)}")
        for name in ("camera_hold_after_s", "max_heartbeat_age_s", "max_position_age_s", "max_range_age_s",
                     "max_frame_age_s", "max_status_age_s"):
            require_positive(name, getattr(self, name))


# -- what comes in ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class OperatorCommand:
    """An operator's signal as it arrived: from whom, so that its acknowledgement goes back there."""

    signal: Signal
    source: tuple[int, int] = (255, 190)        # MAVLink system, component
    command_id: int = 0                          # the MAV_CMD it came as, for the acknowledgement


@dataclass(frozen=True)
class Health:
    """How fresh the shell's inputs are at this step (autopilot seconds; inf: never seen)."""

    heartbeat_age_s: float = 0.0
    vehicle_known: bool = True                   # a HEARTBEAT has told armed and mode
    position_age_s: float = 0.0                  # LOCAL_POSITION_NED
    ekf_problem: str | None = None               # why the EKF is not healthy, None if it is (or unknown)
    gps_problem: str | None = None               # a GPS without a 3D fix, None if it has one (or there is none)
    ekf_report_age_s: float = 0.0                # since the last EKF_STATUS_REPORT (0: the autopilot sends none)
    gps_report_age_s: float = 0.0                # since the last GPS_RAW_INT (0: the autopilot sends none)
    range_age_s: float = 0.0                     # DISTANCE_SENSOR
    range_min_m: float = 0.0                     # its min_distance: it cannot read closer than this
    frame_age_s: float = 0.0                     # since the camera's last frame
    battery_pct: float | None = None             # remaining, None if not reported


@dataclass(frozen=True)
class StepInputs:
    t: float                                     # on the autopilot's timeline: the frame's capture time, or now
    telemetry: Telemetry                         # paired with t (TelemetryHistory.at)
    health: Health
    frame: np.ndarray | None = None              # BGR, new since the last step; None: no new frame
    commands: tuple[OperatorCommand, ...] = ()
    frame_latency_s: float = 0.0                 # the frame's age at this step: now - its capture time


# -- what goes out ---------------------------------------------------------------------------------
class AckResult(str, Enum):
    """MAV_RESULT names of the acknowledgements we give."""

    ACCEPTED = "ACCEPTED"
    DENIED = "DENIED"
    TEMPORARILY_REJECTED = "TEMPORARILY_REJECTED"


@dataclass(frozen=True)
class Ack:
    command: OperatorCommand
    result: AckResult
    reason: str = ""


class Severity(str, Enum):
    INFO = "INFO"
    WARNING = "WARNING"


@dataclass(frozen=True)
class StatusText:
    severity: Severity
    text: str


@dataclass(frozen=True)
class Decision:
    t: float
    state: State
    in_control: bool
    setpoint: tuple[float, float, float, float] | None = None   # level frame fwd, right, down m/s; yaw rate
    requests: tuple[AutopilotRequest, ...] = ()
    acks: tuple[Ack, ...] = ()
    texts: tuple[StatusText, ...] = ()
    command: Command | None = None               # the pipeline's, when it ran (for logs and reports)
    transitions: tuple[Transition, ...] = ()
    error_m: float | None = None                 # horizontal distance the controller acted on
    anchor: Anchor | None = None                 # what the setpoint also holds (Command.anchor)
    attitude: AttitudeSetpoint | None = None             # an attitude target instead of the setpoint (Command.attitude)


class Supervisor:
    """The service's rules over one pipeline; `cycles` gives the operator signals of the paper's experiments."""

    def __init__(self, config: CoreConfig, safety: SafetySettings, cycles: CycleMission | None = None,
                 profile: AutopilotProfile = ARDUPILOT):
        self.config = config
        self.safety = safety
        self.cycles = cycles
        self.profile = profile
        self.pipeline = Pipeline(config, profile=profile)
        self.in_control = False          # between takeoff and touchdown, while GUIDED is ours
        self.suspended = False           # not ours until a takeoff signal: the pilot's, or released by us
        self.battery_warned = False      # the low battery has been reported
        self.battery_acted = False       # ... and acted on while in control (land or hold)
        self.pending: set[Signal] = set()   # operator signals latched until the mission takes them
        self._touched_down = False       # LANDED by the mission's own touchdown: its disarm requests go out
        self._refusal: str | None = None
        self._last_t = -math.inf
        self._out: _Outbox = _Outbox()
        self.refused_senders = 0         # operator commands from ids not in the safety settings
        self._claim_since: float | None = None   # streaming to take control (PX4's OFFBOARD) since
        self._asked_t = -math.inf        # the last take-control or hand-over request
        self._handover: AutopilotRequest | None = None   # the hold asked at the last release

    @property
    def state(self) -> State:
        return self.pipeline.state

    @property
    def done(self) -> bool:
        """The cycle mission has flown all its attempts and the vehicle rests disarmed."""
        return self.cycles is not None and self.cycles.done and self.state == State.LANDED

    # -- life cycle ---------------------------------------------------------------------------------
    def start(self, t: float, telemetry: Telemetry) -> Decision:
        """(Re)start on a fresh link: never assume LANDED in the air. In GUIDED nobody else is flying
        it, so resume (re-localizing); in any other mode wait for a takeoff signal."""
        state = initial_state(telemetry)
        self._restart_pipeline(state)
        self.pending.clear()
        if state == State.LANDED:
            self.in_control = self.suspended = False
        else:
            ours = self.profile.in_control(telemetry.mode)
            self.in_control, self.suspended = ours, not ours
            self._out.say(Severity.WARNING,
                          f"airborne at start: {'re-localizing' if ours else 'waiting for takeoff signal'}")
        return self._decision(t, None)

    def link_lost(self, t: float) -> Decision:
        """The autopilot link is gone: nothing can be sent; stop commanding until start() again."""
        self.in_control = False
        return self._decision(t, None)

    def stop(self, t: float, telemetry: Telemetry, why: str) -> Decision:
        """The service is stopping: in control, hold; else, still in the companion's mode (PX4's OFFBOARD, landed
        and disarmed), hand the vehicle over."""
        if self.in_control:
            self._release(telemetry, hold=True, why=why)
        elif (hand_over := self.profile.let_go(telemetry.mode, telemetry.armed)) is not None:
            self._out.requests.append(hand_over)
        return self._decision(t, None)

    # -- one step -------------------------------------------------------------------------------------
    def step(self, x: StepInputs) -> Decision:
        tel = x.telemetry
        if self.suspended and not tel.armed:
            self.suspended = False                  # landed and disarmed while not ours: start afresh
            self._restart_pipeline(State.LANDED)
        for command in x.commands:
            self._answer(command, x)
        self._check_camera(x)
        self._check_battery(x)
        if self.suspended:
            # Released while still in the companion's mode (PX4 has not confirmed the handover yet): keep
            # streaming a stop, and ask again, until the heartbeat shows the hold.
            if self.profile.keep_streaming(tel.mode, tel.armed):
                self._ask(x.t, self._handover or self.profile.let_go(tel.mode, tel.armed))
                return self._decision(x.t, None, (0.0, 0.0, 0.0, 0.0))
            return self._decision(x.t, None)

        t = max(x.t, self._last_t)
        self._last_t = t
        signals = set(self.pending)
        if self.cycles is not None:
            signals |= self._cycle_signals(x)
        before = self.state
        command = self.pipeline.step(Observation(t, tel, x.frame, signals=frozenset(signals),
                                                 latency_s=x.frame_latency_s,
                                                 gps_lost=x.health.gps_problem is not None,
                                                 ekf_lost=x.health.ekf_problem is not None))
        if command.state != before:
            self._touched_down = before == State.LANDING and command.state == State.LANDED
        if self.cycles is not None:
            self.cycles.observe(t, command.state)
        self._consume_signals(command.state)
        for event in command.events:
            self._out.say(Severity.WARNING if isinstance(event, PlatformLost) else Severity.INFO, str(event))

        # On attitude targets the companion's own request takes the vehicle to the attitude mode: still ours.
        ours = self.profile.in_control(tel.mode) or (command.attitude is not None
                                                     and tel.mode == self.profile.attitude_mode)
        if command.state == State.LANDED:
            self.in_control = False
        elif not self.in_control and ours:
            self.in_control = True
        elif self.in_control and not ours:
            self._release(tel, hold=False)
            self._out.say(Severity.WARNING, f"mode {tel.mode}: pilot has control")
            return self._decision(t, command)
        claiming = self._claim(t, tel.mode, command.state)
        for request in command.requests:
            # On the ground the core asks to disarm whenever the vehicle is armed; only after its own
            # touchdown is that the companion's call: a pilot who armed by hand keeps the vehicle armed.
            if not isinstance(request, Disarm) or self._touched_down:
                self._out.requests.append(request)
        setpoint, anchor, attitude = None, None, None
        streaming = self.in_control or claiming or self.profile.keep_streaming(tel.mode, tel.armed)
        if streaming and command.v_level is not None:
            setpoint, anchor = (*command.v_level, command.yaw_rate), command.anchor
        elif streaming and command.attitude is not None:
            attitude = command.attitude
        elif self.profile.keep_streaming(tel.mode, tel.armed):
            setpoint = (0.0, 0.0, 0.0, 0.0)
        return self._decision(t, command, setpoint, anchor, attitude)

    def _claim(self, t: float, mode: str, state: State) -> bool:
        """Whether the companion streams to take control now: on an autopilot that wants the stream running
        before its mode (PX4's OFFBOARD), from the takeoff (or resume) until the heartbeat shows the mode; the
        mode is asked once the stream has run long enough."""
        if self.profile.stream_before_control_s <= 0 or self.in_control or state == State.LANDED:
            self._claim_since = None
            return False
        if self._claim_since is None:
            self._claim_since = t
        self._ask(t, self.profile.take_control(mode, t - self._claim_since))
        return True

    def _ask(self, t: float, request: AutopilotRequest | None) -> None:
        """A mode request that repeats until the heartbeat shows it, at most once per request_retry_s."""
        if request is not None and t - self._asked_t >= self.config.mission.request_retry_s:
            self._asked_t = t
            self._out.requests.append(request)

    # -- operator signals ---------------------------------------------------------------------------
    def _answer(self, command: OperatorCommand, x: StepInputs) -> None:
        system, component = command.source
        if system not in self.safety.operator_system_ids or component not in self.safety.operator_component_ids:
            self.refused_senders += 1
            self._out.acks.append(Ack(command, AckResult.DENIED, f"sender {system}/{component} may not command"))
            self._out.say(Severity.WARNING, f"{command.signal.value} from {system}/{component} refused: not an operator")
            return
        result, why = self._accept(command.signal, x)
        self._out.acks.append(Ack(command, result, why))
        if why:
            severity = Severity.INFO if result == AckResult.ACCEPTED else Severity.WARNING
            self._out.say(severity, f"{command.signal.value} {result.value.lower()}: {why}")

    def _accept(self, signal: Signal, x: StepInputs) -> tuple[AckResult, str]:
        state = self.state
        airborne = initial_state(x.telemetry) != State.LANDED
        if signal == Signal.TAKEOFF:
            if self.suspended and not airborne:
                self.suspended = False              # it came down while not ours: start afresh
                self._restart_pipeline(State.LANDED)
                state = self.state
            problems = self.preflight(x, airborne=self.suspended)
            if problems:
                return AckResult.DENIED, "; ".join(problems)
            if self.suspended:
                self.suspended = False
                self.battery_acted = False
                self._restart_pipeline(State.RELOCALIZING)
                if self.profile.stream_before_control_s <= 0:     # else _claim asks, once the stream has run
                    self._out.requests.append(SetMode(self.profile.control_mode))
                return AckResult.ACCEPTED, "resuming: re-localizing"
            if state != State.LANDED:
                return AckResult.TEMPORARILY_REJECTED, f"already flying ({state.value})"
            self.pending.add(Signal.TAKEOFF)
            return AckResult.ACCEPTED, ""
        if self.suspended:
            return AckResult.TEMPORARILY_REJECTED, "not in control: send takeoff to resume"
        if signal == Signal.LAND:
            if state != State.TRACKING:
                return AckResult.TEMPORARILY_REJECTED, f"land needs TRACKING, state is {state.value}"
            self.pending.add(Signal.LAND)
            return AckResult.ACCEPTED, ""
        if state != State.LANDING:
            return AckResult.TEMPORARILY_REJECTED, f"abort needs LANDING, state is {state.value}"
        self.pending.add(Signal.ABORT)
        return AckResult.ACCEPTED, ""

    def _consume_signals(self, state: State) -> None:
        if state != State.LANDED:
            self.pending.discard(Signal.TAKEOFF)
        if state != State.TRACKING:
            self.pending.discard(Signal.LAND)
        if state != State.LANDING:
            self.pending.discard(Signal.ABORT)

    def _cycle_signals(self, x: StepInputs) -> set[Signal]:
        wanted = set(self.cycles.signals(x.t))
        if Signal.TAKEOFF in wanted:
            refusal = "; ".join(self.preflight(x)) or None
            if refusal is not None and refusal != self._refusal:
                self._out.say(Severity.WARNING, f"takeoff held: {refusal}")
            self._refusal = refusal
            if refusal is not None:
                wanted.discard(Signal.TAKEOFF)
        return wanted

    def preflight(self, x: StepInputs, airborne: bool = False) -> list[str]:
        """Why a takeoff (or a resume from the air) must not happen now; empty if it may."""
        s, h, tel = self.safety, x.health, x.telemetry
        problems = []
        if h.heartbeat_age_s > s.max_heartbeat_age_s:
            problems.append("autopilot heartbeat stale")
        if not h.vehicle_known:
            problems.append("autopilot state unknown")
        elif not airborne and tel.armed and tel.landed_state != LANDED_ON_GROUND:
            problems.append("vehicle armed and not on the ground")
        elif not airborne and self.state == State.LANDED and self.profile.keep_streaming(tel.mode, tel.armed):
            problems.append("landed: waiting for the autopilot to disarm (COM_DISARM_LAND)")
        if h.position_age_s > s.max_position_age_s:
            problems.append("no local position (EKF)")
        if h.ekf_problem is not None:
            problems.append(h.ekf_problem)
        if h.gps_problem is not None:
            problems.append(h.gps_problem)      # the EKF dead-reckons for seconds, then its failsafe lands
        # A report that stopped coming says nothing of now: its last good news must not let a takeoff through.
        for name, age in (("EKF_STATUS_REPORT", h.ekf_report_age_s), ("GPS_RAW_INT", h.gps_report_age_s)):
            if age > s.max_status_age_s:
                problems.append(f"{name} stale ({age:.1f} s old)")
        if h.range_age_s > s.max_range_age_s:
            problems.append("rangefinder silent")
        elif h.range_min_m > self.config.mission.touchdown_range_max_m:
            problems.append(f"rangefinder reads nothing below {h.range_min_m:.2f} m: cannot tell the touchdown "
                            f"(at most {self.config.mission.touchdown_range_max_m:.2f} m)")
        if h.frame_age_s > s.max_frame_age_s:
            problems.append("no camera frames")
        if h.battery_pct is not None and h.battery_pct <= s.battery_low_pct:
            problems.append(f"battery low ({h.battery_pct:.0f}%)")
        return problems

    # -- giving up control ------------------------------------------------------------------------------
    def _release(self, telemetry: Telemetry, hold: bool, why: str = "") -> None:
        """Stop commanding until a takeoff signal; with hold, put the autopilot in the safe hold mode."""
        self.in_control = False
        self.suspended = True
        self.pending.clear()
        self._handover = None
        if hold:
            # On attitude targets the EKF is lost: a hold that needs a position (BRAKE, LOITER) would be refused.
            mode = self.profile.hold_mode("LAND" if self.pipeline.mission.attitude else self.safety.hold_mode)
            self._handover = SetMode(mode)
            self._asked_t = self._last_t
            self._out.say(Severity.WARNING, f"{why}: switching to {mode}")
            self._out.requests.append(self._handover)

    def _check_camera(self, x: StepInputs) -> None:
        frozen = x.health.frame_age_s
        if self.in_control and frozen > self.safety.camera_hold_after_s \
                and initial_state(x.telemetry) != State.LANDED:
            self._release(x.telemetry, hold=True, why=f"camera: no frame for {frozen:.1f} s")

    def _check_battery(self, x: StepInputs) -> None:
        """At or below the threshold: report it once; and each time the companion is in control, act on it
        once: land on the platform if it is in view, else hold (a landing under way continues)."""
        pct = x.health.battery_pct
        if pct is None or pct > self.safety.battery_low_pct:
            return
        if not self.battery_warned:
            self.battery_warned = True
            if not self.in_control:
                self._out.say(Severity.WARNING, f"battery low ({pct:.0f}%)")
        if not self.in_control or self.battery_acted:
            return
        state = self.state
        if state in (State.TAKING_OFF, State.TRACKING) and not self._platform_in_view(x.t):
            state = State.RELOCALIZING          # out of view: no landing to make
        if state == State.LANDING:
            self.battery_acted = True
            self._out.say(Severity.WARNING, "battery low: landing continues")
        elif state == State.TRACKING:
            self.battery_acted = True
            self._out.say(Severity.WARNING, "battery low: landing on the platform")
            self.pending.add(Signal.LAND)
        elif state == State.RELOCALIZING:
            self.battery_acted = True
            self._release(x.telemetry, hold=True, why="battery low, platform not in view")
        # TAKING_OFF with the platform in view: decided once tracking starts.

    def _platform_in_view(self, t: float) -> bool:
        seen = self.pipeline.mission.m.last_seen_t
        return seen is not None and t - seen <= self.config.mission.loss_timeout_s

    # -- helpers ------------------------------------------------------------------------------------------
    def use_profile(self, profile: AutopilotProfile) -> None:
        """The autopilot is known (its heartbeat, or the configuration): fly its rules from the next start()."""
        self.profile = profile

    def _restart_pipeline(self, state: State) -> None:
        self.pipeline = Pipeline(self.config, state, self.profile)
        self._last_t = -math.inf

    def _decision(self, t: float, command: Command | None,
                  setpoint: tuple[float, float, float, float] | None = None,
                  anchor: Anchor | None = None, attitude: AttitudeSetpoint | None = None) -> Decision:
        out, self._out = self._out, _Outbox()
        error = None
        if command is not None and command.error_level is not None and self.in_control:
            error = float(math.hypot(*command.error_level))
        transitions = tuple(e for e in command.events if isinstance(e, Transition)) if command else ()
        return Decision(t, self.state, self.in_control, setpoint, tuple(out.requests), tuple(out.acks),
                        tuple(out.texts), command, transitions, error, anchor, attitude)


class _Outbox:
    """What one call has decided so far."""

    def __init__(self):
        self.requests: list[AutopilotRequest] = []
        self.acks: list[Ack] = []
        self.texts: list[StatusText] = []

    def say(self, severity: Severity, text: str) -> None:
        self.texts.append(StatusText(severity, text))

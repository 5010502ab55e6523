"""The lockstep closed loop: world + autopilot model + companion core in one process, no sockets.

Physics runs at 1/120 s through `Autopilot.step`. Every camera frame is
rendered from the ground truth at its capture time and handed to the
companion's `Supervisor` (the very rules the flight service flies by, with
the pipeline inside) when it is delivered, `latency_s` later (the same
`CameraFeed` as the real-time runner). The companion never sees the truth: it
gets what a companion gets on the wire (`TelemetryLink`): attitude at 50 Hz
and local position/velocity at 30 Hz from the autopilot's sensor readings,
the rangefinder at its own rate, armed, mode and landed state, all in the
link's own `TelemetryHistory`, and each frame is paired with it by the link's
rule (`TelemetryHistory.at`). What the supervisor decides (requests and
velocity setpoints) reaches the autopilot `link_latency_s` later, as over a
serial or UDP link. The operator's signals come from a `CycleMission`.
The scenario's sensor and air faults (sitl_mock/sim/faults.py) act through the
world; its link and camera faults need a wire and are not applied here. The
EKF's health reaches the supervisor as the link's EKF_STATUS_REPORT rule reads
it (at every step: the real link has it at 2 Hz).

Everything the harness reports is ground truth: the errors, the touchdowns,
and whether a landing succeeded (see `AttemptJudge`).
"""
from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from companion.config import CompanionConfig
from companion.core import requests as companion_requests
from companion.core.cycle_mission import CycleConfig, CycleMission
from companion.core.mission import State
from companion.core.pipeline import Command
from companion.core.requests import AutopilotRequest
from companion.core.supervisor import Decision, Health, StepInputs, Supervisor
from companion.mavlink.link import EkfStatus, GpsStatus
from companion.mavlink.telemetry import Attitude, Home, LocalPosition, TelemetryHistory, Vehicle, rangefinder_reading
from companion.core.autopilot_profile import ARDUPILOT, PROFILES, AutopilotProfile
from sitl_mock.sim.autopilot import (IGNORE_ACC, IGNORE_POS, IGNORE_YAW, Arm, AttitudeTarget, Autopilot, Disarm,
                                     Frame, MavResult, PositionTarget, Request, SetMode, Takeoff)
from sitl_mock.sim.personality import make_autopilot
from sitl_mock.sim.camera_feed import CameraFeed, CapturedFrame
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.sensors import ekf_status_flags, gps_fix
from sitl_mock.sim.tracking_error import ErrorStats
from sitl_mock.sim.world import World

PHYSICS_DT_S = 1.0 / 120.0
ATTITUDE_RATE_HZ = 50.0
POSITION_RATE_HZ = 30.0
LINK_LATENCY_S = 0.02
SETTLE_S = 2.0               # after the last attempt, so its touchdown and disarm resolve
HISTORY_S = 1.0              # telemetry kept for pairing; far more than the camera latency
VELOCITY_AND_YAW_RATE = IGNORE_POS | IGNORE_ACC | IGNORE_YAW
ANCHORED_VELOCITY_AND_YAW_RATE = IGNORE_ACC | IGNORE_YAW    # a position too: an offset from the vehicle's (link.py)
_TIME_EPS_S = 1e-9

LOG_COLUMNS = ("t", "state", "error_x", "error_y", "error_z", "target_error_x", "target_error_y", "detected",
               "uav_n", "uav_e", "uav_d", "ugv_n", "ugv_e", "platform_est_n", "platform_est_e",
               "cmd_v_fwd", "cmd_v_right", "cmd_v_down")


# -- ground truth ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class TruthSample:
    """The ground truth at a frame's capture time; errors are platform minus UAV."""

    t: float
    error_x: float           # forward, in the UAV's heading frame (yaw only), m
    error_y: float           # right
    error_z: float           # down: the UAV's height above the deck top
    airborne: bool           # world.contact is None
    p_world_uav: tuple[float, float, float]
    ugv_ne: tuple[float, float]


def truth_sample(world: World) -> TruthSample:
    s, d = world.truth, world.deck_pose()
    dn, de = d.north - s.p_world[0], d.east - s.p_world[1]
    c, sn = math.cos(s.yaw), math.sin(s.yaw)
    return TruthSample(world.t, c * dn + sn * de, -sn * dn + c * de, -d.height_m - float(s.p_world[2]),
                       world.contact is None, (float(s.p_world[0]), float(s.p_world[1]), float(s.p_world[2])),
                       (d.north, d.east))


# -- what the companion receives -----------------------------------------------------------
class TelemetryLink:
    """The companion's view of the autopilot, as MAVLink telemetry gives it: the same `TelemetryHistory`
    the link fills, read with the same pairing rule.

    Attitude and local position are sent every 1/rate s, stamped when sent (as the mock's server stamps
    them with its time_boot_ms); each rangefinder reading is passed on with its sample time, with
    `rangefinder_reading`'s rule for readings below the minimum and beyond the maximum; the vehicle's
    state (armed, mode, landed state) as the autopilot has it; home once the autopilot has one (it sets
    it at arming; HOME_POSITION is not sent before).
    """

    def __init__(self, autopilot: Autopilot, profile: AutopilotProfile = ARDUPILOT,
                 attitude_rate_hz: float = ATTITUDE_RATE_HZ, position_rate_hz: float = POSITION_RATE_HZ):
        self.autopilot = autopilot
        self.profile = profile
        self.history = TelemetryHistory(HISTORY_S)
        self._sensors = autopilot.world.sensors
        cfg = autopilot.world.config.sensors
        self._range_limits_cm = (round(cfg.rangefinder_min_m * 100.0), round(cfg.rangefinder_max_m * 100.0))
        self._periods = (1.0 / attitude_rate_hz, 1.0 / position_rate_hz)
        self._next = [0.0, 0.0]

    def poll(self, t: float) -> None:
        s, h = self._sensors, self.history
        if self._due(0, t) and s.attitude is not None:
            a = s.attitude
            h.attitudes.add(Attitude(t, a.roll, a.pitch, a.yaw, (a.rollspeed, a.pitchspeed, a.yawspeed)))
        if self._due(1, t) and s.ekf is not None and s.ekf.aiding:   # as the server publishes LOCAL_POSITION_NED
            h.positions.add(LocalPosition(t, s.ekf.p_local, s.ekf.v_local))
            if self.profile.height_from_relative_alt:          # GLOBAL_POSITION_INT, as often
                h.relative_alt = (t, self.autopilot.relative_alt_m())
        r = s.range
        if r is not None and (h.ranges.latest is None or r.t > h.ranges.latest.t):
            h.ranges.add(rangefinder_reading(r.t, round(r.distance_m * 100.0), *self._range_limits_cm))
        ap = self.autopilot
        h.vehicle = Vehicle(t, ap.armed, int(ap.mode), self.profile.mode_name(int(ap.mode)), int(ap.landed_state), 0)
        if ap.home_local is not None and (h.home is None or tuple(h.home.p_ned) != tuple(ap.home_local)):
            h.home = Home(t, tuple(float(v) for v in ap.home_local))

    def _due(self, i: int, t: float) -> bool:
        if t + _TIME_EPS_S < self._next[i]:
            return False
        self._next[i] += self._periods[i]
        if self._next[i] <= t:
            self._next[i] = t + self._periods[i]
        return True

    def health(self, t: float, frame_age_s: float = 0.0) -> Health:
        """What the service's health checks would see: the world's own link is always alive."""
        pos, rng = self.history.positions.latest, self.history.ranges.latest
        battery, ekf = self._sensors.battery, self._sensors.ekf
        return Health(
            heartbeat_age_s=0.0, vehicle_known=True,
            position_age_s=t - pos.t if pos is not None else math.inf,
            range_age_s=abs(t - rng.t) if rng is not None else math.inf,
            range_min_m=rng.min_m if rng is not None else 0.0,
            frame_age_s=frame_age_s,
            ekf_problem=EkfStatus.uniform(t, ekf_status_flags(ekf), ekf.variance).problem if ekf is not None else None,
            gps_problem=GpsStatus(t, gps_fix(self.autopilot.world.faults, t)[0]).problem,
            battery_pct=float(battery.remaining_pct) if battery is not None else None,
        )


class CommandLink:
    """What the companion sends, delivered to the autopilot latency_s later, in order."""

    def __init__(self, autopilot: Autopilot, profile: AutopilotProfile, latency_s: float):
        self.autopilot = autopilot
        self.profile = profile
        self.latency_s = latency_s
        self.rejected: list[tuple[float, Request]] = []
        self._queue: deque[tuple[float, Request | PositionTarget | AttitudeTarget]] = deque()

    def send(self, t: float, decision: Decision) -> None:
        for request in decision.requests:
            self._queue.append((t + self.latency_s, to_autopilot_request(request, self.profile)))
        if decision.setpoint is not None:
            *velocity, yaw_rate = decision.setpoint
            anchor = decision.anchor
            mask = VELOCITY_AND_YAW_RATE if anchor is None else ANCHORED_VELOCITY_AND_YAW_RATE
            target = PositionTarget(Frame.BODY_NED, mask, position=anchor.offset if anchor else (0.0, 0.0, 0.0),
                                    velocity=tuple(velocity), yaw_rate=yaw_rate)
            self._queue.append((t + self.latency_s, target))
        if decision.attitude is not None:
            a = decision.attitude
            self._queue.append((t + self.latency_s, AttitudeTarget(a.roll, a.pitch, a.yaw, a.thrust)))

    def deliver(self, t: float) -> None:
        while self._queue and self._queue[0][0] <= t + _TIME_EPS_S:
            _, message = self._queue.popleft()
            if isinstance(message, PositionTarget):
                self.autopilot.set_position_target(message)
            elif isinstance(message, AttitudeTarget):
                self.autopilot.set_attitude_target(message)
            elif self.autopilot.command(message) != MavResult.ACCEPTED:
                self.rejected.append((t, message))


def to_autopilot_request(request: AutopilotRequest, profile: AutopilotProfile) -> Request:
    if isinstance(request, companion_requests.SetMode):
        return SetMode(profile.custom_mode(request.mode))
    if isinstance(request, companion_requests.Arm):
        return Arm()
    if isinstance(request, companion_requests.Disarm):
        return Disarm()
    if isinstance(request, companion_requests.Takeoff):
        return Takeoff(request.altitude_m)
    raise ValueError(f"unknown autopilot request {request!r}")


# -- attempts, judged by the truth ---------------------------------------------------------
@dataclass(frozen=True)
class AttemptResult:
    index: int                          # 1-based
    start_t: float                      # the land signal
    end_t: float | None
    outcome: str | None                 # the companion's: touchdown, relocalized, aborted (None: unfinished)
    success: bool                       # by the truth: see AttemptJudge
    surface: str | None                 # where it touched down: deck, ground (None: it did not)
    touchdown_error_m: float | None     # drone centre to deck centre at the touchdown on the deck
    crashed: bool = False
    touchdown_distance_m: float | None = None   # the same at the touchdown on whatever surface (ground too)


class AttemptJudge:
    """Turns the companion's attempts into ground-truth results.

    An attempt succeeded when the companion ended it in a touchdown, the last
    touchdown the world recorded during it was on the deck and not a crash,
    and the drone was still on the deck (world.contact == "deck") when it was
    disarmed. A touchdown attempt is judged at the first disarm after the land
    signal, else when the next takeoff starts or the run ends.
    """

    def __init__(self, world: World, mission: CycleMission):
        self.world = world
        self.mission = mission
        self.results: list[AttemptResult] = []
        self._disarms: list[tuple[float, str | None]] = []      # (t, world.contact)

    def disarmed(self, t: float) -> None:
        self._disarms.append((t, self.world.contact))

    def poll(self, state: State | None, final: bool = False) -> list[AttemptResult]:
        """Judge what can be judged now; returns the newly judged attempts."""
        new = []
        for attempt in self.mission.attempts[len(self.results):]:
            if attempt.outcome is None and not final:
                break
            disarm = next(((t, c) for t, c in self._disarms if t >= attempt.start_t), None)
            if attempt.outcome == "touchdown" and disarm is None and state != State.TAKING_OFF and not final:
                break
            new.append(self._judge(len(self.results) + len(new) + 1, attempt, disarm))
        self.results.extend(new)
        return new

    def _judge(self, index: int, attempt, disarm) -> AttemptResult:
        end = attempt.end_t if attempt.end_t is not None else self.world.t
        touchdown = next((td for td in reversed(self.world.touchdowns) if attempt.start_t <= td.t <= end), None)
        distance = float(math.hypot(*touchdown.offset_deck_m)) if touchdown is not None else None
        error = distance if touchdown is not None and touchdown.on_deck else None
        success = (attempt.outcome == "touchdown" and touchdown is not None and touchdown.on_deck
                   and not touchdown.crashed and disarm is not None and disarm[1] == "deck")
        return AttemptResult(index, attempt.start_t, attempt.end_t, attempt.outcome, success,
                             touchdown.surface if touchdown else None, error,
                             touchdown.crashed if touchdown else False, distance)


# -- the result ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LogRow:
    t: float
    state: str
    error_x: float
    error_y: float
    error_z: float
    target_error_x: float | None
    target_error_y: float | None
    detected: bool
    uav_n: float
    uav_e: float
    uav_d: float
    ugv_n: float
    ugv_e: float
    platform_est_n: float | None
    platform_est_e: float | None
    cmd_v_fwd: float | None
    cmd_v_right: float | None
    cmd_v_down: float | None


@dataclass(frozen=True)
class FlightResult:
    """One flight's figures, all from the ground truth.

    The horizontal errors (platform centre minus UAV centre in the UAV's
    heading frame) are sampled at every frame while the UAV is airborne
    (world.contact is None): the rests on the deck between attempts, where
    the error is the fixed offset of the touchdown and the drone does not
    fly, are left out, since counting them would flatter the MAE.
    `tracking_errors` keeps only the frames from the first TRACKING to the
    touchdown (so not the takeoff climb, where NAV_TAKEOFF holds a world
    position while the deck drives away); `takeoff_errors` the climb alone.
    """

    attempts: tuple[AttemptResult, ...]
    total_test_time_s: float            # from the start to the end of the last attempt
    sim_time_s: float
    wall_time_s: float
    relocalizations: int                # entries into RELOCALIZING, for whatever reason
    errors: ErrorStats
    ground_touchdowns: int
    crashes: int
    rejected_requests: int
    frames: int
    trace: tuple[LogRow, ...] = ()
    tracking_errors: ErrorStats = dataclasses.field(default_factory=ErrorStats)
    takeoff_errors: ErrorStats = dataclasses.field(default_factory=ErrorStats)

    @property
    def successful_landings(self) -> int:
        return sum(a.success for a in self.attempts)

    @property
    def first_try_success_rate(self) -> float:
        """Successful landings over attempts (land signals)."""
        return self.successful_landings / len(self.attempts) if self.attempts else math.nan

    @property
    def touchdown_errors_m(self) -> list[float]:
        return [a.touchdown_error_m for a in self.attempts if a.success]

    def table2(self) -> dict:
        """The paper's Table 2 fields and ours, with the JSON keys of the campaign output."""
        td = self.touchdown_errors_m
        return {
            "total_test_time_s": self.total_test_time_s,
            "attempts": len(self.attempts),
            "successful_landings": self.successful_landings,
            "relocalizations": self.relocalizations,
            "max_abs_error_x_m": float(self.errors.max_abs_x),
            "mae_x_m": float(self.errors.mae_x),
            "max_abs_error_y_m": float(self.errors.max_abs_y),
            "mae_y_m": float(self.errors.mae_y),
            "mae_tracking_x_m": float(self.tracking_errors.mae_x),
            "mae_tracking_y_m": float(self.tracking_errors.mae_y),
            "mae_takeoff_x_m": float(self.takeoff_errors.mae_x),
            "mae_takeoff_y_m": float(self.takeoff_errors.mae_y),
            "first_try_success_rate": self.first_try_success_rate,
            "touchdown_error_mean_m": sum(td) / len(td) if td else math.nan,
            "touchdown_error_max_m": max(td) if td else math.nan,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
        }


# -- the loop ------------------------------------------------------------------------------
class LockstepFlight:
    """One flight, stepped by `step()` (one physics step); `run_flight` runs it to the end.

    Tests may step it themselves and interfere between steps (hide frames, say).
    """

    def __init__(self, scenario: Scenario, companion_config: CompanionConfig, cycles: CycleConfig, seed: int,
                 max_sim_s: float, log_path: Path | str | None = None,
                 progress: Callable[[AttemptResult], None] | None = None, keep_trace: bool = False,
                 physics_dt_s: float = PHYSICS_DT_S, link_latency_s: float = LINK_LATENCY_S,
                 settle_s: float = SETTLE_S, autopilot: str = "ardupilot"):
        world_config = dataclasses.replace(scenario.world, seed=seed)
        self.world = World(world_config, scenario.faults)
        self.autopilot = make_autopilot(autopilot, self.world, scenario.autopilot)
        profile = PROFILES[autopilot]
        self.feed = CameraFeed(scenario.camera, world_config.platform, seed)
        self.mission = CycleMission(cycles)
        self.supervisor = Supervisor(companion_config, companion_config.service.safety, self.mission, profile)
        self.telemetry = TelemetryLink(self.autopilot, profile)
        self.link = CommandLink(self.autopilot, profile, link_latency_s)
        self.judge = AttemptJudge(self.world, self.mission)
        self.errors = ErrorStats()
        self.tracking_errors = ErrorStats()
        self.takeoff_errors = ErrorStats()
        self.max_sim_s = max_sim_s
        self.physics_dt_s = physics_dt_s
        self.settle_s = settle_s
        self.progress = progress
        self.state = self.supervisor.state
        self.relocalizations = 0
        self.frames = 0
        self.done_t: float | None = None
        self.last_command: Command | None = None
        self.last_decision: Decision | None = None
        self._trace: list[LogRow] | None = [] if keep_trace else None
        self._truth_at_capture: dict[int, TruthSample] = {}
        self._log_file = open(log_path, "w", newline="") if log_path is not None else None
        self._log = csv.writer(self._log_file) if self._log_file else None
        if self._log:
            self._log.writerow(LOG_COLUMNS)
        self._wall0 = time.perf_counter()

    @property
    def finished(self) -> bool:
        w = self.world
        if w.t + _TIME_EPS_S >= self.max_sim_s:
            return True
        return self.done_t is not None and w.t + _TIME_EPS_S >= self.done_t + self.settle_s

    def step(self) -> None:
        """One physics step, then every frame delivered by now through the companion."""
        w, ap = self.world, self.autopilot
        was_armed = ap.armed
        self.link.deliver(w.t)
        ap.step(self.physics_dt_s)
        if was_armed and not ap.armed:
            self.judge.disarmed(w.t)
        self.telemetry.poll(w.t)
        seq = self.feed.seq
        released = self.feed.step(w)
        if self.feed.seq != seq:
            self._truth_at_capture[seq] = truth_sample(w)
        for frame in released:
            self._companion_step(frame)
        self._report(self.judge.poll(self.state))

    def _companion_step(self, frame: CapturedFrame) -> None:
        t = frame.t_capture_s
        inputs = StepInputs(t, self.telemetry.history.at(t), self.telemetry.health(self.world.t), frame.frame,
                            frame_latency_s=self.world.t - t)
        decision = self.supervisor.step(inputs)
        self.relocalizations += sum(c.after == State.RELOCALIZING for c in decision.transitions)
        self.state = decision.state
        # Done once the last touchdown is disarmed: PX4 disarms itself 2 s after it (COM_DISARM_LAND).
        if self.mission.done and self.done_t is None and not self.autopilot.armed:
            self.done_t = self.world.t
        self.link.send(self.world.t, decision)
        self.last_decision = decision
        self.last_command = decision.command
        self.frames += 1
        truth = self._truth_at_capture.pop(frame.seq)
        if truth.airborne:
            self.errors.add(truth.error_x, truth.error_y)
            phase = self.takeoff_errors if self.state == State.TAKING_OFF else self.tracking_errors
            phase.add(truth.error_x, truth.error_y)
        if self._log or self._trace is not None:
            row = _log_row(truth, decision)
            if self._log:
                self._log.writerow(_csv_values(row))
            if self._trace is not None:
                self._trace.append(row)

    def _report(self, judged: list[AttemptResult]) -> None:
        if self.progress:
            for attempt in judged:
                self.progress(attempt)

    def run(self) -> FlightResult:
        try:
            while not self.finished:
                self.step()
        finally:
            self.close()
        return self.result()

    def close(self) -> None:
        if self._log_file:
            self._log_file.close()
            self._log_file, self._log = None, None

    def result(self) -> FlightResult:
        self._report(self.judge.poll(self.state, final=True))
        tds = self.world.touchdowns
        last_end = max((a.end_t for a in self.mission.attempts if a.end_t is not None), default=self.world.t)
        return FlightResult(
            attempts=tuple(self.judge.results),
            total_test_time_s=last_end if self.mission.done else self.world.t,
            sim_time_s=self.world.t,
            wall_time_s=time.perf_counter() - self._wall0,
            relocalizations=self.relocalizations,
            errors=dataclasses.replace(self.errors),
            tracking_errors=dataclasses.replace(self.tracking_errors),
            takeoff_errors=dataclasses.replace(self.takeoff_errors),
            ground_touchdowns=sum(td.surface == "ground" for td in tds),
            crashes=sum(td.crashed for td in tds),
            rejected_requests=len(self.link.rejected),
            frames=self.frames,
            trace=tuple(self._trace or ()),
        )


def run_flight(scenario: Scenario, companion_config: CompanionConfig, cycles: CycleConfig, seed: int,
               max_sim_s: float, log_path: Path | str | None = None,
               progress: Callable[[AttemptResult], None] | None = None, **options) -> FlightResult:
    """Fly `cycles` in lockstep until the mission is done (plus SETTLE_S) or max_sim_s.

    options: keep_trace (the log rows in the result, for plots), physics_dt_s,
    link_latency_s, settle_s.
    """
    return LockstepFlight(scenario, companion_config, cycles, seed, max_sim_s, log_path, progress, **options).run()


def _log_row(truth: TruthSample, decision: Decision) -> LogRow:
    cmd = decision.command
    e, est = (cmd.error_level, cmd.estimate) if cmd is not None else (None, None)
    v = decision.setpoint[:3] if decision.setpoint is not None else None
    return LogRow(
        truth.t, decision.state.value, truth.error_x, truth.error_y, truth.error_z,
        e[0] if e else None, e[1] if e else None, cmd is not None and cmd.detection is not None,
        *truth.p_world_uav, *truth.ugv_ne,
        est.p_world[0] if est else None, est.p_world[1] if est else None,
        *(v if v is not None else (None, None, None)),
    )


def _csv_values(row: LogRow) -> list:
    out = []
    for name in LOG_COLUMNS:
        value = getattr(row, name)
        if value is None:
            out.append("")
        elif isinstance(value, bool):
            out.append(int(value))
        elif isinstance(value, float):
            out.append(f"{value:.4f}")
        else:
            out.append(value)
    return out

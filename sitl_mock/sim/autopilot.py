"""A model of ArduCopter's rules, driven by typed requests.

Modes by ArduCopter's custom_mode numbers, arming, takeoff, landing, the
guided-mode setpoint frames and timeout, RTL to home and the auto-disarm, as
observed on ArduCopter SITL (V4.7). The MAVLink server translates messages to
and from this model; the lockstep harness drives it directly, so every figure
the project reports includes these rules.

The model steers with the EKF's estimate, not the ground truth: a position hold
drifts with the EKF, as a real one does.

Failsafes of its own, as ArduCopter's source has them:
- The EKF failsafe (ArduCopter/ekf_check.cpp): checked at 10 Hz while armed; each check with the EKF's
  variances at or above FS_EKF_THRESH (0.8 by default, Parameters.cpp; 0 turns the check off) or no usable
  position counts up, each good one counts down; 10 in a row (1 s) trigger it: in a mode that needs a
  position (GUIDED, LOITER, BRAKE, RTL) FS_EKF_ACTION 1 (LAND, the default) switches to LAND "with pause"
  (4 s, LAND_WITH_DELAY_MS in config.h, before the descent); already in LAND it stops using the position.
  LAND entered without a usable position (mode_land.cpp's nogps_run) holds the attitude level with no
  position control: the vehicle drifts with the wind as it descends. The failsafe clears when the count
  is back at 0; the mode stays LAND until someone changes it.
- GUID_TIMEOUT (3 s; mode_guided.cpp): a velocity target older than that is zeroed: the vehicle stops and
  holds where it is; an attitude target older than that is levelled, with no climb.
Attitude targets (SET_ATTITUDE_TARGET, GCS_MAVLink_Copter.cpp; mode_guided.cpp's angle_control_run): taken in
GUIDED and GUIDED_NOGPS, a lean and heading with the thrust read as a climb rate (0.5 none, 1 WPNAV_SPEED_UP,
0 WPNAV_SPEED_DN down). GUIDED_NOGPS flies only them (from level, no climb, as it is entered) and needs no
position, so the EKF failsafe takes no action in it.
Each is recorded in `failsafes` as (time, name) when it acts, so a campaign can tell who acted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pymavlink import mavutil

from sitl_mock.sim.frames import level_to_world_xy, wrap_pi
from sitl_mock.sim.vehicle import VehicleCommand
from sitl_mock.sim.world import World


# The modes this model implements, with ArduCopter's custom_mode numbers as pymavlink knows them (the
# companion's link takes them from there too: one definition on both sides of the wire).
_MODE_NUMBERS = {name: number for number, name in mavutil.mode_mapping_acm.items()}
Mode = IntEnum("Mode", {name: _MODE_NUMBERS[name] for name in ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND",
                                                               "BRAKE", "GUIDED_NOGPS")})


class MavResult(IntEnum):
    """MAV_RESULT values, as COMMAND_ACK carries them."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(IntEnum):
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE carries it."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Frame(IntEnum):
    """MAV_FRAME values accepted by SET_POSITION_TARGET_LOCAL_NED."""

    LOCAL_NED = 1
    LOCAL_OFFSET_NED = 7
    BODY_NED = 8
    BODY_OFFSET_NED = 9


# POSITION_TARGET_TYPEMASK bits
IGNORE_POS = 0b000_000_111
IGNORE_VEL = 0b000_111_000
IGNORE_ACC = 0b111_000_000
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

LAND_CHECK_LARGE_ANGLE_RAD = math.radians(15.0)   # ArduCopter's LAND_CHECK_LARGE_ANGLE_CD (1500)
FORCE_MAGIC = 21196      # param2 of ARM_DISARM that forces a disarm (ArduPilot forces arming with 2989)
ARMABLE_MODES = (Mode.STABILIZE, Mode.GUIDED, Mode.LOITER)


# -- requests ---------------------------------------------------------------
@dataclass(frozen=True)
class Arm:
    force: bool = False


@dataclass(frozen=True)
class Disarm:
    force: bool = False


@dataclass(frozen=True)
class SetMode:
    custom_mode: int


@dataclass(frozen=True)
class Takeoff:
    altitude_m: float          # above home


@dataclass(frozen=True)
class Land:
    pass


Request = Arm | Disarm | SetMode | Takeoff | Land


@dataclass(frozen=True)
class PositionTarget:
    """The fields of SET_POSITION_TARGET_LOCAL_NED the model uses (SI units, NED or FRD)."""

    frame: int
    type_mask: int
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acceleration: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    yaw_rate: float = 0.0


@dataclass(frozen=True)
class AttitudeTarget:
    """The fields of SET_ATTITUDE_TARGET the model uses: the attitude as Euler angles (rad) and the thrust (0..1,
    read as a climb rate). The server turns an ill-defined message (thrust or some body rates ignored, a
    quaternion not of unit length) into `None`: ArduCopter then starts its angle control again (level, no climb)."""

    roll: float
    pitch: float
    yaw: float
    thrust: float


@dataclass(frozen=True)
class AutopilotConfig:
    """ArduCopter parameters the model honours (defaults: ArduCopter's, and the issue's observations)."""

    takeoff_climb_mps: float = 1.5       # a guided takeoff's climb to 4 m on the real SITL: 1.3 m/s from 0.5 to
                                         # 3.5 m, 1.6 m/s at most
    spool_up_s: float = 1.6              # NAV_TAKEOFF to lift-off on the real SITL (spool-up, then the throttle's
                                         # TKOFF_SLEW_TIME ramp): 0.08 m up after 1.76 s, 0.24 m after 2.06 s
    guided_timeout_s: float = 3.0        # GUID_TIMEOUT
    land_speed_mps: float = 0.5          # LAND_SPEED
    land_speed_high_mps: float = 1.5     # WPNAV_SPEED_DN, above LAND_ALT_LOW (an attitude target's thrust 0
                                         # descends at it)
    land_alt_low_m: float = 10.0         # LAND_ALT_LOW
    rtl_alt_m: float = 15.0              # RTL_ALT
    rtl_climb_mps: float = 2.5           # WPNAV_SPEED_UP (an attitude target's thrust 1 climbs at it)
    wp_speed_mps: float = 5.0            # WPNAV_SPEED (the airframe limits it further)
    disarm_delay_s: float = 10.0         # DISARM_DELAY
    land_detect_s: float = 1.75          # contact to ON_GROUND: ArduCopter SITL, 3 of 3 landings (config/ardupilot/README.md)
    pos_gain_per_s: float = 1.0          # position-hold P gain
    yaw_gain_per_s: float = 2.0
    fs_ekf_thresh: float = 0.8           # FS_EKF_THRESH (0: no EKF check)
    fs_ekf_action: int = 1               # FS_EKF_ACTION: 1 LAND (the default), 2 ALT_HOLD (not modelled: LAND)
    land_pause_s: float = 4.0            # LAND_WITH_DELAY_MS: a failsafe's LAND waits this long before descending

    def params(self) -> dict[str, float]:
        """What PARAM_REQUEST_READ answers, in ArduCopter's names and units."""
        return {"WPNAV_SPEED_UP": self.rtl_climb_mps * 100.0, "WPNAV_SPEED_DN": self.land_speed_high_mps * 100.0,
                "LAND_SPEED": self.land_speed_mps * 100.0, "FS_EKF_THRESH": self.fs_ekf_thresh,
                "FS_EKF_ACTION": float(self.fs_ekf_action), "GUID_TIMEOUT": self.guided_timeout_s}


EKF_CHECK_PERIOD_S = 0.1                 # ekf_check runs at 10 Hz
EKF_CHECK_ITERATIONS_MAX = 10            # ... and 10 bad checks in a row (1 s) trigger the failsafe
POSITION_MODES = (Mode.GUIDED, Mode.LOITER, Mode.BRAKE, Mode.RTL)   # flightmode->requires_GPS()
GUIDED_MODES = (Mode.GUIDED, Mode.GUIDED_NOGPS)                      # flightmode->in_guided_mode()


@dataclass
class _Guided:
    """What GUIDED is doing: a position target, a velocity target, or a takeoff."""

    kind: str = "pos"                     # "pos", "vel", "posvel", "takeoff", "angle"
    p_target: np.ndarray | None = None    # local NED
    v_target: np.ndarray | None = None    # local NED
    a_target: np.ndarray | None = None    # local NED; position+velocity targets only (posvelaccel)
    yaw_target: float | None = None
    yaw_rate: float = 0.0
    tilt: tuple[float, float] = (0.0, 0.0)   # angle: roll, pitch (rad)
    climb_mps: float = 0.0                # angle: up
    stamp: float = 0.0                    # when the last setpoint arrived
    takeoff_start: float = 0.0


class Autopilot:
    """ArduCopter's rules over a `World`. `step(dt)` runs the controllers and the world."""

    autopilot_id = 3              # MAV_AUTOPILOT_ARDUPILOTMEGA, the HEARTBEAT's autopilot field

    def __init__(self, world: World, config: AutopilotConfig | None = None):
        self.world = world
        self.config = config or AutopilotConfig()
        self.mode = Mode.STABILIZE
        self.armed = False
        self.land_complete = True
        self.home_local: np.ndarray | None = None
        self.statustexts: list[tuple[int, str]] = []   # (MAV_SEVERITY, text), drained by the server
        self.ignored_setpoints = 0
        self._guided = _Guided()
        self._hold_p: np.ndarray | None = None         # LOITER / BRAKE / LAND horizontal hold
        self._rtl_phase = "climb"
        self._contact_since: float | None = None
        self._landed_since: float | None = None
        self._pending: _Guided | None = None           # setpoint that takes over once a takeoff is airborne
        self.failsafes: list[tuple[float, str]] = []   # (time, name) each time one of its own failsafes acted
        self.ekf_failsafe = False
        self._ekf_fail_count = 0
        self._next_ekf_check = 0.0
        self._land_no_position = False                 # LAND without a usable position: no horizontal hold
        self._land_pause_until = -math.inf
        self._guided_timed_out = False
        self.last_setpoint_t: float | None = None      # when the last setpoint GUIDED took arrived

    # -- state the server reports ---------------------------------------------
    @property
    def t(self) -> float:
        return self.world.t

    @property
    def time_boot_ms(self) -> int:
        return int(self.world.t * 1000.0)

    @property
    def landed_state(self) -> LandedState:
        # GCS_MAVLINK_Copter::landed_state: land_complete first, so a takeoff still on the deck is ON_GROUND.
        if self.land_complete:
            return LandedState.ON_GROUND
        if self.armed and self.mode == Mode.GUIDED and self._guided.kind == "takeoff":
            return LandedState.TAKEOFF
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def p_est(self) -> np.ndarray:
        return np.array(self.world.sensors.ekf.p_local)

    def yaw_est(self) -> float:
        return self.world.sensors.attitude.yaw

    def _say(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text))

    # -- commands ---------------------------------------------------------------
    def command(self, request: Request) -> MavResult:
        if isinstance(request, Arm):
            return self._arm(request.force)
        if isinstance(request, Disarm):
            return self._disarm(request.force)
        if isinstance(request, SetMode):
            return self._set_mode(request.custom_mode)
        if isinstance(request, Takeoff):
            return self._takeoff(request.altitude_m)
        if isinstance(request, Land):
            return self._set_mode(Mode.LAND)
        return MavResult.UNSUPPORTED

    def _arm(self, force: bool) -> MavResult:
        if self.armed:
            return MavResult.ACCEPTED
        if self.mode not in ARMABLE_MODES and not force:
            self._say(3, f"Arm: Mode not armable ({self.mode.name})")
            return MavResult.FAILED
        self.armed = True
        self.home_local = self.p_est()       # ArduCopter sets home where it arms
        self._landed_since = self.t
        if self.mode == Mode.GUIDED:
            self._guided = _Guided(p_target=self.p_est(), stamp=self.t)
        return MavResult.ACCEPTED

    def _disarm(self, force: bool) -> MavResult:
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.land_complete and not force:
            self._say(3, "Disarm: vehicle is flying")
            return MavResult.FAILED
        self._do_disarm("Disarming motors")
        return MavResult.ACCEPTED

    def _do_disarm(self, why: str) -> None:
        self.armed = False
        self.land_complete = True
        self._say(6, why)

    def _set_mode(self, custom_mode: int) -> MavResult:
        try:
            mode = Mode(custom_mode)
        except ValueError:
            self._say(3, f"Mode change failed: mode {custom_mode} not available")
            return MavResult.FAILED
        p = self.p_est()
        if mode == Mode.GUIDED and self.mode != Mode.GUIDED:
            self._guided = _Guided(p_target=p, stamp=self.t)
        if mode == Mode.GUIDED_NOGPS and self.mode != Mode.GUIDED_NOGPS:
            self._guided = self._level()                  # angle_control_start
        if mode in (Mode.LOITER, Mode.BRAKE, Mode.LAND):
            self._hold_p = p.copy()
        self._land_no_position = mode == Mode.LAND and not self.world.sensors.ekf.position_ok
        self._land_pause_until = -math.inf
        if mode == Mode.RTL:
            if self.home_local is None and self.armed:
                return MavResult.FAILED
            self._rtl_phase = "climb"
        self.mode = mode
        return MavResult.ACCEPTED

    def _takeoff(self, altitude_m: float) -> MavResult:
        if self.mode != Mode.GUIDED or not self.armed or not self.land_complete or altitude_m <= 0:
            return MavResult.FAILED
        p = self.p_est()
        target = p.copy()
        target[2] = self.home_local[2] - altitude_m
        # Again while still spooling up: auto_takeoff.start() sets the altitude, the motors' run-up goes on.
        start = self._guided.takeoff_start if self._guided.kind == "takeoff" else self.t
        self._guided = _Guided(kind="takeoff", p_target=target, stamp=self.t, takeoff_start=start)
        return MavResult.ACCEPTED

    def set_position_target(self, target: PositionTarget) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: honoured only in GUIDED, silently ignored otherwise."""
        if self.mode != Mode.GUIDED or not self.armed:
            self.ignored_setpoints += 1
            return
        self.last_setpoint_t = self.t
        g_prev = self._guided
        g = self._parse_target(target)
        if g_prev.kind == "takeoff" and self.land_complete:
            # Still spooling up on the deck: the takeoff goes on and the newest
            # setpoint takes over once airborne.
            self._pending = g
            return
        if "posvel" in (g.kind, g_prev.kind) and g.kind != g_prev.kind and g_prev.kind != "takeoff":
            # A new GUIDED submode: pva_control_start initialises the position controller. (Only changes to and
            # from position+velocity are modelled: the companion's velocity stream never changes submode.)
            self.world.vehicle.restart_controller()
        self._guided = g

    def set_attitude_target(self, target: AttitudeTarget | None) -> None:
        """SET_ATTITUDE_TARGET: honoured in GUIDED and GUIDED_NOGPS (armed), silently ignored otherwise. None (an
        ill-defined message): GUIDED holds where it is, GUIDED_NOGPS levels with no climb (mode_guided.init)."""
        if self.mode not in GUIDED_MODES or not self.armed:
            self.ignored_setpoints += 1
            return
        self.last_setpoint_t = self.t
        if target is None:
            self._guided = self._level() if self.mode == Mode.GUIDED_NOGPS else _Guided(p_target=self.p_est(),
                                                                                      stamp=self.t)
            return
        c = self.config
        thrust = min(max(target.thrust, 0.0), 1.0)
        speed = c.rtl_climb_mps if thrust > 0.5 else c.land_speed_high_mps
        self._guided = _Guided(kind="angle", tilt=(target.roll, target.pitch), climb_mps=(thrust - 0.5) * 2.0 * speed,
                               yaw_target=wrap_pi(target.yaw), stamp=self.t)

    def _level(self) -> _Guided:
        """Angle control from its start: level, the present heading, no climb."""
        return _Guided(kind="angle", yaw_target=self.yaw_est(), stamp=self.t)

    def _parse_target(self, target: PositionTarget) -> _Guided:
        """A setpoint as what the controller flies, in local NED; a frame it cannot use is a stop (ArduCopter
        stops the vehicle; PX4 has only these frames too)."""
        if target.frame not in tuple(Frame):
            return _Guided(p_target=self.p_est(), stamp=self.t)
        m = target.type_mask
        # ArduCopter: any of a vector's ignore bits ignores all of it (MAVLINK_SET_POS_TYPE_MASK_*_IGNORE).
        use_pos = not m & IGNORE_POS
        use_vel = not m & IGNORE_VEL
        use_acc = not m & IGNORE_ACC
        body = target.frame in (Frame.BODY_NED, Frame.BODY_OFFSET_NED)
        offset = target.frame != Frame.LOCAL_NED
        yaw = self.yaw_est()

        def to_local(vec: tuple[float, float, float]) -> np.ndarray:
            v = np.array(vec, dtype=float)
            if body:                      # body frames are rotated by yaw only
                v[0], v[1] = level_to_world_xy(v[0], v[1], yaw)
            return v

        g = _Guided(stamp=self.t)
        if use_pos:
            g.p_target = to_local(target.position) + (self.p_est() if offset else 0.0)
        if use_vel:
            g.v_target = to_local(target.velocity)
        g.kind = "posvel" if use_pos and use_vel else "pos" if use_pos else "vel" if use_vel else "pos"
        if g.kind == "posvel" and use_acc:
            g.a_target = to_local(target.acceleration)
        if not use_pos and not use_vel:   # acceleration-only: not modelled, stop safely
            g.p_target = self.p_est()
        if not m & IGNORE_YAW:
            g.yaw_target = wrap_pi(target.yaw + (yaw if body else 0.0))
        elif not m & IGNORE_YAW_RATE:
            g.yaw_rate = target.yaw_rate
        return g

    # -- control loop ---------------------------------------------------------------
    def step(self, dt: float) -> None:
        cmd = self._control(dt)
        self.world.step(dt, cmd, self.armed)
        self._land_detector(cmd)
        if self.t + 1e-9 >= self._next_ekf_check:
            self._next_ekf_check = self.t + EKF_CHECK_PERIOD_S
            self._ekf_check()

    def _ekf_check(self) -> None:
        """ArduCopter's ekf_check (see the module docstring)."""
        c, ekf = self.config, self.world.sensors.ekf
        if not self.armed or c.fs_ekf_thresh <= 0:
            self._ekf_fail_count, self.ekf_failsafe = 0, False
            return
        if ekf.variance >= c.fs_ekf_thresh or not ekf.position_ok:
            if not self.ekf_failsafe:
                self._ekf_fail_count += 1
                if self._ekf_fail_count >= EKF_CHECK_ITERATIONS_MAX:
                    self._ekf_failsafe_event()
        elif self._ekf_fail_count > 0:
            self._ekf_fail_count -= 1
            if self.ekf_failsafe and self._ekf_fail_count == 0:
                self.ekf_failsafe = False
                self._say(6, "EKF failsafe cleared")

    def _ekf_failsafe_event(self) -> None:
        self.ekf_failsafe = True
        self._say(2, "EKF variance")
        if self.mode == Mode.LAND:
            self._land_no_position = True
            self.failsafes.append((self.t, "EKF failsafe: LAND without position"))
        elif self.mode in POSITION_MODES:
            self._set_mode(Mode.LAND)
            self._land_pause_until = self.t + self.config.land_pause_s
            self._say(2, "EKF Failsafe: changed to LAND Mode")
            self.failsafes.append((self.t, "EKF failsafe: LAND"))

    def _land_detector(self, cmd: VehicleCommand) -> None:
        w = self.world
        if not self.armed:
            self.land_complete = True
            return
        if w.contact is None:
            self._contact_since = None
            if self.land_complete and self._guided.kind != "takeoff":
                self.land_complete = False      # bounced or pushed off: flying again
            return
        if self._contact_since is None or (not self.land_complete and self._land_check_fails(cmd)):
            self._contact_since = w.t           # the detector's count starts again
        if not self.land_complete and w.t - self._contact_since >= self.config.land_detect_s:
            self.land_complete = True
            self._landed_since = w.t
        if self.land_complete:
            if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):   # these modes disarm as soon as landed
                self._do_disarm("Disarming motors: landed")
            elif self._guided.kind != "takeoff" and w.t - self._landed_since >= self.config.disarm_delay_s:
                self._do_disarm("Disarming motors: auto disarm")

    def _land_check_fails(self, cmd: VehicleCommand) -> bool:
        """What resets ArduCopter's land detector count in GUIDED on a surface (land_detector.cpp): a lean target
        above 15 degrees (LAND_CHECK_LARGE_ANGLE_CD), or no descent demanded (the throttle mix then stays high).
        LAND and RTL soften their horizontal target once the vehicle may be landed, so the lean stays small there."""
        if self.mode not in GUIDED_MODES or self._guided.kind == "takeoff":
            return False
        return self.world.vehicle.lean_target_rad > LAND_CHECK_LARGE_ANGLE_RAD or cmd.v_world_sp[2] <= 0.0

    def _control(self, dt: float) -> VehicleCommand:
        if not self.armed:
            return VehicleCommand()
        p_sp = tilt = None
        if self.mode in GUIDED_MODES and self._guided.kind == "angle":
            v, yaw_rate, tilt = self._angle_control()
        elif self.mode == Mode.GUIDED:
            v, yaw_rate, p_sp = self._guided_control(dt)
        elif self.mode in (Mode.LOITER, Mode.BRAKE):
            v, yaw_rate = self._hold(self._hold_p), 0.0
        elif self.mode == Mode.LAND:
            v, yaw_rate = self._land_control(), 0.0
        elif self.mode == Mode.RTL:
            v, yaw_rate = self._rtl_control(), 0.0
        else:
            v, yaw_rate = self._stabilize_control(), 0.0
        taking_off = self.mode == Mode.GUIDED and self._guided.kind == "takeoff"
        if self.land_complete and not taking_off:
            # Landed: motors at ground idle. Only a takeoff lifts the vehicle.
            return VehicleCommand(motors_on=True, ground_idle=True)
        return VehicleCommand(tuple(v), yaw_rate, motors_on=True, takeoff=taking_off, tilt_sp=tilt, p_world_sp=p_sp)

    def _hold(self, p_target: np.ndarray, v_ff: np.ndarray | None = None, max_xy: float | None = None) -> np.ndarray:
        c = self.config
        v = c.pos_gain_per_s * (p_target - self.p_est())
        if v_ff is not None:
            v = v + v_ff
        limit = max_xy or c.wp_speed_mps
        n = math.hypot(v[0], v[1])
        if n > limit:
            v[:2] *= limit / n
        v[2] = min(max(v[2], -c.rtl_climb_mps), c.land_speed_high_mps)
        return v

    def _guided_control(self, dt: float) -> tuple[np.ndarray, float, tuple[float, float, float, float] | None]:
        """GUIDED's velocity target, yaw rate, and for a position+velocity target on the ArduCopter airframe its
        horizontal position (true frame) and acceleration, which that airframe's controller shapes its desired
        state towards (posvelaccel_control_run); other airframes have no such controller and hold the position
        with a P term here."""
        c, g = self.config, self._guided
        if g.kind == "takeoff":
            if self._pending is not None and not self.land_complete:
                self._guided, self._pending = self._pending, None
                return self._guided_control(dt)
            if self.t - g.takeoff_start < c.spool_up_s:
                return np.zeros(3), 0.0, None
            self.land_complete = False
            p = self.p_est()
            dz = g.p_target[2] - p[2]
            if abs(dz) < 0.05:
                # Complete: position control on from where the stop left it (ArduCopter: auto_takeoff.complete_pos).
                self._guided = _Guided(p_target=np.array([p[0], p[1], g.p_target[2]]), stamp=self.t)
            # Horizontally a stop, not a return: takeoff.cpp relaxes the NE controller on the deck (its targets
            # follow the deck's motion), then input_vel_accel_NE(0, 0) brings the velocity it lifted off with to
            # zero. On the real SITL that stop came at the lean angle's acceleration (VehicleCommand.takeoff),
            # 1.2-2.3 m past the lift-off at 4 m/s.
            v = np.zeros(3)
            v[2] = -min(c.takeoff_climb_mps, max(0.0, -dz * c.pos_gain_per_s)) if dz < 0 else 0.0
            return v, 0.0, None
        self._pending = None
        timed_out = self._guided_timeout(g.kind in ("vel", "posvel"), "GUID_TIMEOUT: stopped")
        p_sp = None
        if timed_out:
            v = np.zeros(3)            # GUID_TIMEOUT: the velocity target is zeroed
            yaw_rate = 0.0
        else:
            if g.kind == "vel":
                v = g.v_target.copy()
            elif g.kind == "posvel":
                # The target moves on with its velocity and acceleration (update_pos_vel_accel_xy).
                a = g.a_target if g.a_target is not None else np.zeros(3)
                g.p_target = g.p_target + g.v_target * dt + 0.5 * a * dt * dt
                g.v_target = g.v_target + a * dt
                v = self._hold(g.p_target, g.v_target)
                if self.world.vehicle.shapes_position_target:
                    true_minus_est = self.world.vehicle.state.p_world[:2] - self.p_est()[:2]
                    p_sp = (float(g.p_target[0] + true_minus_est[0]), float(g.p_target[1] + true_minus_est[1]),
                            float(a[0]), float(a[1]))
                    v[:2] = g.v_target[:2]
            else:
                v = self._hold(g.p_target)
            yaw_rate = g.yaw_rate
        if g.yaw_target is not None:
            yaw_rate = c.yaw_gain_per_s * wrap_pi(g.yaw_target - self.yaw_est())
        return v, yaw_rate, p_sp

    def _guided_timeout(self, applies: bool, name: str) -> bool:
        """Whether GUIDED's last target is older than GUID_TIMEOUT (for a kind of target it applies to); recorded
        in `failsafes` under name once per lapse."""
        timed_out = applies and self.t - self._guided.stamp > self.config.guided_timeout_s
        if timed_out and not self._guided_timed_out:
            self.failsafes.append((self.t, name))
        self._guided_timed_out = timed_out
        return timed_out

    def _angle_control(self) -> tuple[np.ndarray, float, tuple[float, float]]:
        """GUIDED's angle control (angle_control_run): the climb rate, a yaw rate towards the heading, the lean;
        an attitude target older than GUID_TIMEOUT is levelled with no climb."""
        c, g = self.config, self._guided
        if self._guided_timeout(True, "GUID_TIMEOUT: levelled"):
            return np.zeros(3), 0.0, (0.0, 0.0)
        yaw_rate = c.yaw_gain_per_s * wrap_pi(g.yaw_target - self.yaw_est())
        return np.array([0.0, 0.0, -g.climb_mps]), yaw_rate, g.tilt

    def _height_above_surface(self) -> float:
        r = self.world.sensors.range
        if r is not None and r.in_range:
            return r.distance_m
        return self.home_local[2] - self.p_est()[2] if self.home_local is not None else 0.0

    def _descent(self) -> float:
        c = self.config
        return c.land_speed_high_mps if self._height_above_surface() > c.land_alt_low_m else c.land_speed_mps

    def _land_control(self) -> np.ndarray:
        if self._land_no_position:
            # Attitude held level, no position control: the airframe drifts with the air (nogps_run).
            v = self.world.wind_world().copy()
        else:
            target = self._hold_p.copy()
            target[2] = self.p_est()[2]
            v = self._hold(target)
        v[2] = 0.0 if self.t < self._land_pause_until else self._descent()
        return v

    def _rtl_control(self) -> np.ndarray:
        c, p, home = self.config, self.p_est(), self.home_local
        if self._rtl_phase == "climb":
            z_target = min(p[2], home[2] - c.rtl_alt_m)
            target = np.array([p[0], p[1], z_target])
            if abs(p[2] - z_target) < 0.2:
                self._rtl_phase = "return"
            return self._hold(target)
        if self._rtl_phase == "return":
            target = np.array([home[0], home[1], p[2]])
            if math.hypot(home[0] - p[0], home[1] - p[1]) < 0.5:
                self._rtl_phase = "land"
                self._hold_p = target
            return self._hold(target)
        return self._land_control()

    def _stabilize_control(self) -> np.ndarray:
        # No RC in the loop: the throttle stick sits at its minimum, so the
        # vehicle sinks fast and coasts horizontally, as a real one would.
        v = self.world.truth.v_world.copy()
        v[2] = self.world.config.vehicle.vmax_z_mps
        return v

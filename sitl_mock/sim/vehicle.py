"""Multicopter dynamics: the airframe as the autopilot's velocity controller leaves it.

Two models, chosen by `MulticopterConfig.model`:

* `arducopter` (the default): ArduCopter's GUIDED velocity control, in the
  shape AC_PosControl gives it (V4.7.0-dev: `input_vel_accel_NE_m`,
  `shape_vel_accel_xy`, `update_NE_controller`). The commanded velocity is
  shaped into a desired velocity and acceleration with a jerk limit
  (PSC_JERK_XY) and an acceleration limit (WPNAV_ACCEL); the desired position,
  the integral of that, is held by a P controller (PSC_POSXY_P) feeding a
  velocity PID (PSC_VELXY_*), whose acceleration demand, plus the desired
  acceleration, is limited by the lean angle (ANGLE_MAX) and turned into a
  tilt. The attitude target follows the demanded tilt with ATC_INPUT_TC, the
  body follows the target with the airframe's own lag, and only the body's
  tilt accelerates the vehicle (against linear drag). Vertical: the climb rate
  shaped with PSC_JERK_Z and WPNAV_ACCEL_Z, then a first-order lag.
  `python -m sitl_mock.lab.fit_vehicle` fits it to a recorded ArduCopter SITL
  flight (data/arducopter_guided_velocity_response.csv).
* `first_order`: the commanded velocity reached with one time constant and an
  acceleration limit, the tilt following the acceleration (an AR.Drone-class
  quad in tum_simulator, which the paper flew). It is about twice as fast as
  ArduCopter.

Either way the body tilts to produce the horizontal acceleration, so the
camera, which is fixed to the body, looks where the tilt points it. Contact
with the deck or the ground is resolved by the world, not here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_mock.sim.frames import level_to_world_xy, world_to_level_xy, wrap_pi

GRAVITY_MPS2 = 9.80665
MODELS = ("arducopter", "first_order")
# A GUIDED takeoff from the real SITL's ship at 4 m/s (SIM_SHIP_PSIZE 200): after the lift-off the speed fell from
# 3.6 to 0.8 m/s in 0.54 s (5.1 m/s^2, no ramp of WPNAV_ACCEL and PSC_JERK_XY's size) and the climb reached 0.5 m in
# about 0.55 s (the throttle already above hover when land_complete clears). So a takeoff is shaped at the lean
# angle's acceleration and PILOT_ACCEL_Z, with a jerk this large (about 0.05 s to reach either).
TAKEOFF_JERK_MPS3 = 100.0
FIRST_ORDER_VMAX_XY_MPS = 2.0      # tum_simulator's horizontal limit (the AR.Drone the paper flew)


@dataclass(frozen=True)
class ArduCopterConfig:
    """ArduCopter's parameters under its own names and units; the airframe's own in lower case.

    The upper-case defaults are those the recording ran with (its first line) and ArduCopter's Copter
    defaults for the rest (AC_PosControl.cpp, AC_WPNav.cpp). The lower-case ones are no ArduCopter
    parameter: they describe the simulated airframe and were fitted to the recording by
    `python -m sitl_mock.lab.fit_vehicle` (on its step segments).
    """

    ANGLE_MAX: float = 3000.0        # cdeg: lean angle limit
    ATC_INPUT_TC: float = 0.15       # s: attitude input shaping time constant
    PSC_JERK_XY: float = 5.0         # m/s^3: horizontal jerk limit of the input shaping
    PSC_POSXY_P: float = 1.0         # 1/s: position error to velocity
    PSC_VELXY_P: float = 2.0         # 1/s: velocity error to acceleration
    PSC_VELXY_I: float = 1.0         # 1/s^2
    PSC_VELXY_D: float = 0.25        # (dimensionless: velocity error rate to acceleration)
    PSC_VELXY_IMAX: float = 1000.0   # cm/s^2
    PSC_VELXY_FLTE: float = 5.0      # Hz: velocity error filter
    PSC_VELXY_FLTD: float = 5.0      # Hz: derivative filter
    WPNAV_ACCEL: float = 250.0       # cm/s^2: horizontal acceleration limit of the input shaping
    WPNAV_SPEED: float = 1000.0      # cm/s: horizontal speed limit
    PSC_JERK_Z: float = 5.0          # m/s^3: vertical jerk limit of the input shaping
    WPNAV_ACCEL_Z: float = 100.0     # cm/s^2: vertical acceleration limit of the input shaping
    PILOT_ACCEL_Z: float = 250.0     # cm/s^2: a takeoff's vertical acceleration (ArduCopter's default)
    # The airframe, fitted by `python -m sitl_mock.lab.fit_vehicle` (on the recording's steps).
    attitude_lag_s: float = 0.0125   # s: the body's tilt behind the attitude target (rate loop, motors)
    drag_per_s: float = 0.26875      # 1/s: linear drag, relative to the air
    climb_tau_s: float = 0.04375     # s: the climb rate behind its shaped target

    def __post_init__(self) -> None:
        positive = ("ANGLE_MAX", "ATC_INPUT_TC", "PSC_JERK_XY", "PSC_VELXY_FLTE", "PSC_VELXY_FLTD",
                    "WPNAV_ACCEL", "WPNAV_SPEED", "PSC_JERK_Z", "WPNAV_ACCEL_Z", "PILOT_ACCEL_Z")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("PSC_POSXY_P", "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D", "PSC_VELXY_IMAX",
                     "attitude_lag_s", "drag_per_s", "climb_tau_s"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.ANGLE_MAX >= 9000.0:
            raise ValueError(f"ANGLE_MAX must be below 9000 cdeg, got {self.ANGLE_MAX}")


@dataclass(frozen=True)
class FirstOrderConfig:
    """The AR.Drone-class lag: velocity reached with time constant tau_s."""

    tau_s: float = 0.35              # velocity-loop time constant
    vertical_tau_s: float = 0.3
    accel_max_mps2: float = 3.0      # horizontal acceleration limit
    tilt_max_rad: float = math.radians(20.0)
    attitude_tau_s: float = 0.08     # attitude follows the demanded tilt with this lag
    drag_per_s: float = 0.3          # how strongly wind pushes the airframe (1/s)
    gain: float = 1.0                # the share of a horizontal setpoint the loop settles at (PX4 SIH: 0.87)

    def __post_init__(self) -> None:
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")
        for name in ("tau_s", "vertical_tau_s", "accel_max_mps2", "tilt_max_rad", "attitude_tau_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class MulticopterConfig:
    model: str = "arducopter"        # arducopter | first_order
    arducopter: ArduCopterConfig = field(default_factory=ArduCopterConfig)
    first_order: FirstOrderConfig = field(default_factory=FirstOrderConfig)
    vmax_xy_mps: float | None = None  # None: the model's own (WPNAV_SPEED; first_order: tum_simulator's 2 m/s)
    vmax_z_mps: float = 5.0          # tum_simulator's vertical limit
    yaw_rate_max_radps: float = math.radians(100.0)
    yaw_tau_s: float = 0.15

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: {self.model!r} is not one of {', '.join(MODELS)}")
        if self.vmax_xy_mps is not None and not self.vmax_xy_mps > 0.0:
            raise ValueError(f"vmax_xy_mps must be > 0, got {self.vmax_xy_mps}")

    @property
    def horizontal_speed_limit_mps(self) -> float:
        if self.vmax_xy_mps is not None:
            return self.vmax_xy_mps
        return self.arducopter.WPNAV_SPEED / 100.0 if self.model == "arducopter" else FIRST_ORDER_VMAX_XY_MPS


@dataclass(frozen=True)
class VehicleCommand:
    """What the autopilot asks of the airframe for one step."""

    v_world_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_sp: float = 0.0
    motors_on: bool = False        # spinning enough to fly (not idle, not disarmed)
    ground_idle: bool = False      # landed: the autopilot holds its controller reset (make_safe_ground_handling)
    takeoff: bool = False          # a GUIDED takeoff's shaping (takeoff.cpp), as measured on the real SITL: the
                                   # horizontal stop at the lean angle's acceleration, the climb at PILOT_ACCEL_Z
    tilt_sp: tuple[float, float] | None = None   # GUIDED's angle control: roll, pitch of the level frame (rad);
                                   # no horizontal velocity control then (v_world_sp's north and east unused)
    p_world_sp: tuple[float, float, float, float] | None = None   # GUIDED position+velocity: the horizontal
                                   # position target (true frame) the desired position is shaped towards and its
                                   # acceleration (north, east, a_north, a_east); v_world_sp its velocity


@dataclass
class VehicleState:
    """Ground truth of the airframe, world NED."""

    p_world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a_world: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    yaw_rate: float = 0.0


# -- ArduCopter's shaping helpers (AP_Math/control.cpp), on plain (n, e) floats ---------------------------
def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """Linear (gain p) near zero, sqrt(2 a e) beyond, so the output's rate stays within second_ord_lim."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
    else:
        linear_dist = second_ord_lim / (p * p)
        if abs(error) > linear_dist:
            rate = math.copysign(math.sqrt(2.0 * second_ord_lim * (abs(error) - linear_dist / 2.0)), error)
        else:
            rate = error * p
    if dt > 0.0:                     # never overshoot the error within one step
        rate = max(-abs(error) / dt, min(abs(error) / dt, rate))
    return rate


def _sqrt_controller_2d(en: float, ee: float, p: float, second_ord_lim: float, dt: float) -> tuple[float, float]:
    length = math.hypot(en, ee)
    if length <= 0.0:
        return 0.0, 0.0
    k = sqrt_controller(length, p, second_ord_lim, dt) / length
    return en * k, ee * k


def _limit_length(n: float, e: float, limit: float) -> tuple[float, float]:
    length = math.hypot(n, e)
    if length > limit > 0.0:
        return n * limit / length, e * limit / length
    return n, e


def _limit_corner(vn: float, ve: float, an: float, ae: float, accel_max: float) -> tuple[float, float]:
    """Limit an acceleration to accel_max, keeping up to 1/sqrt(2) of it across the velocity for turning."""
    speed = math.hypot(vn, ve)
    if speed <= 0.0:
        return _limit_length(an, ae, accel_max)
    un, ue = vn / speed, ve / speed
    along = an * un + ae * ue
    cn, ce = an - along * un, ae - along * ue
    if along * along <= cn * cn + ce * ce:
        return _limit_length(an, ae, accel_max)
    cn, ce = _limit_length(cn, ce, accel_max / math.sqrt(2.0))
    along_max = math.sqrt(max(0.0, accel_max * accel_max - (cn * cn + ce * ce)))
    along = max(-along_max, min(along_max, along))
    return cn + along * un, ce + along * ue


def _tilt_to_world_accel(tilt: tuple[float, float], yaw: float) -> tuple[float, float]:
    """The horizontal acceleration (north, east) a roll and pitch of the level frame give, the inverse of the
    tilt `Multicopter.step` takes for an acceleration."""
    roll, pitch = tilt
    a_fwd = -GRAVITY_MPS2 * math.tan(pitch)
    a_right = GRAVITY_MPS2 * math.tan(roll) / math.cos(pitch)
    return level_to_world_xy(a_fwd, a_right, yaw)


def _lowpass_alpha(dt: float, cutoff_hz: float) -> float:
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (dt + rc)


class _ArduCopterControl:
    """ArduCopter's GUIDED velocity controller and the airframe under it (see the module docstring)."""

    def __init__(self, config: ArduCopterConfig):
        self.c = config
        self.accel_max = config.WPNAV_ACCEL / 100.0
        self.lean_accel_max = GRAVITY_MPS2 * math.tan(math.radians(config.ANGLE_MAX / 100.0))
        self.reset(None)

    def reset(self, s: VehicleState | None) -> None:
        """Start from the vehicle's present motion, as init_NE_controller does (at lift-off)."""
        self._shape_from(s)
        self.err = [0.0, 0.0]
        self.deriv = [0.0, 0.0]
        self.integ = [0.0, 0.0]
        self.limited = (0.0, 0.0)        # the demand the lean angle limit cut, for the integrator's anti-windup
        self.first = True
        self.accel_target = (0.0, 0.0)   # the lean-limited acceleration demand of the last step (m/s^2)
        self.att_target = [0.0, 0.0]     # attitude target and the body's tilt, as horizontal thrust (m/s^2)
        self.thrust = [0.0, 0.0]
        self.taking_off = False

    def restart(self, s: VehicleState) -> None:
        """A GUIDED submode change (pva_control_start -> init_NE_controller, init_U_controller): the desired
        state starts again from the vehicle's, and the integrator takes the acceleration demanded last, so the
        lean asked for carries on but no position or velocity error is left."""
        self._shape_from(s)
        self.integ = list(self.accel_target)
        self.first = True

    def _shape_from(self, s: VehicleState | None, vertical: bool = True) -> None:
        """The input shaping starts from the vehicle's present motion with no desired acceleration (horizontally
        only, vertical False)."""
        p = (0.0, 0.0, 0.0) if s is None else tuple(float(x) for x in s.p_world)
        v = (0.0, 0.0, 0.0) if s is None else tuple(float(x) for x in s.v_world)
        self.pos_des = [p[0], p[1]]
        self.vel_des = [v[0], v[1]]
        self.acc_des = [0.0, 0.0]
        if vertical:
            self.vz_des, self.az_des = v[2], 0.0

    def step(self, dt: float, v_sp: np.ndarray, s: VehicleState, wind_world: np.ndarray,
             takeoff: bool = False, p_sp: tuple[float, float, float, float] | None = None,
             tilt_sp: tuple[float, float] | None = None) -> tuple[np.ndarray, tuple]:
        """The world acceleration and the horizontal thrust that tilts the body. With a position target
        (GUIDED position+velocity, input_pos_vel_accel_NE_m) the desired position is shaped towards it; without
        one (velocity only) it is the integral of the shaped velocity, whatever the vehicle does. With a tilt
        (GUIDED's angle control: roll, pitch of the level frame) no horizontal controller runs: the lean is the
        attitude target's, and the horizontal shaping starts again from the present motion when it is back."""
        if tilt_sp is None:
            demand = self._velocity_control(dt, v_sp, s, takeoff, p_sp)
        else:
            self._shape_from(s, vertical=False)             # the climb's shaping goes on
            self.integ, self.first, self.taking_off = [0.0, 0.0], True, False
            demand = _limit_length(*_tilt_to_world_accel(tilt_sp, s.yaw), self.lean_accel_max)
            self.accel_target = demand
        return self._attitude_and_climb(dt, demand, v_sp, s, wind_world, takeoff)

    def _velocity_control(self, dt: float, v_sp: np.ndarray, s: VehicleState, takeoff: bool,
                          p_sp: tuple[float, float, float, float] | None) -> tuple[float, float]:
        """The horizontal acceleration demand of the velocity (and position) controller, lean-limited."""
        c = self.c
        if self.taking_off and not takeoff:
            # The takeoff handed over (a setpoint, its end): ArduCopter starts the new submode's shaping from the
            # present motion with no desired acceleration (init_NE_controller), not from the takeoff's hard stop.
            self._shape_from(s)
        self.taking_off = takeoff
        jerk, a_max = (TAKEOFF_JERK_MPS3, self.lean_accel_max) if takeoff else (c.PSC_JERK_XY, self.accel_max)
        # Input shaping (input_vel_accel_NE_m): move the desired state on, then shape towards the command.
        pd, vd, ad = self.pos_des, self.vel_des, self.acc_des
        for i in (0, 1):
            pd[i] += vd[i] * dt + 0.5 * ad[i] * dt * dt
            vd[i] += ad[i] * dt
        vt_n, vt_e = float(v_sp[0]), float(v_sp[1])
        if p_sp is not None:
            # shape_pos_vel_accel_xy: a velocity towards the target position (KPv = jerk / 2 accel, its second-order
            # limit half the acceleration), added to the target's own velocity.
            corr = _sqrt_controller_2d(p_sp[0] - pd[0], p_sp[1] - pd[1], 0.5 * jerk / a_max, 0.5 * a_max, dt)
            vt_n, vt_e = vt_n + corr[0], vt_e + corr[1]
        an, ae = _sqrt_controller_2d(vt_n - vd[0], vt_e - vd[1], jerk / a_max, jerk, dt)
        if vt_n == 0.0 and vt_e == 0.0:
            an, ae = _limit_length(an, ae, a_max)
        else:
            an, ae = _limit_corner(vt_n, vt_e, an, ae, a_max)
        if p_sp is not None:               # shape_vel_accel_xy: the input acceleration added after the limit
            an, ae = an + p_sp[2], ae + p_sp[3]
        dn, de = _limit_length(an - ad[0], ae - ad[1], jerk * dt)
        ad[0] += dn
        ad[1] += de

        # Position P (sqrt controller) plus the desired velocity: the velocity target.
        vn, ve = float(s.v_world[0]), float(s.v_world[1])
        cn, ce = _sqrt_controller_2d(pd[0] - s.p_world[0], pd[1] - s.p_world[1], c.PSC_POSXY_P, a_max, 0.0)
        tn, te = cn + vd[0], ce + vd[1]

        # Velocity PID (AC_PID_2D): filtered error, filtered derivative, integrator with anti-windup.
        err_n, err_e = tn - vn, te - ve
        if self.first:
            self.first = False
            self.err = [err_n, err_e]
            self.deriv = [0.0, 0.0]
        else:
            ka, kd = _lowpass_alpha(dt, c.PSC_VELXY_FLTE), _lowpass_alpha(dt, c.PSC_VELXY_FLTD)
            last = list(self.err)
            for i, e in enumerate((err_n, err_e)):
                self.err[i] += (e - self.err[i]) * ka
                self.deriv[i] += ((self.err[i] - last[i]) / dt - self.deriv[i]) * kd
        di = (self.err[0] * c.PSC_VELXY_I * dt, self.err[1] * c.PSC_VELXY_I * dt)
        before = math.hypot(*self.integ)
        integ = (self.integ[0] + di[0], self.integ[1] + di[1])
        if di[0] * self.limited[0] + di[1] * self.limited[1] > 0.0:
            integ = _limit_length(*integ, before)
        self.integ = list(_limit_length(*integ, c.PSC_VELXY_IMAX / 100.0))
        dem_n = c.PSC_VELXY_P * self.err[0] + self.integ[0] + c.PSC_VELXY_D * self.deriv[0] + ad[0]
        dem_e = c.PSC_VELXY_P * self.err[1] + self.integ[1] + c.PSC_VELXY_D * self.deriv[1] + ad[1]

        # The lean angle limit (limit_accel_xy), then the attitude: target with ATC_INPUT_TC, body behind it.
        lim_n, lim_e = _limit_corner(vd[0], vd[1], dem_n, dem_e, self.lean_accel_max)
        self.limited = (dem_n, dem_e) if (lim_n, lim_e) != (dem_n, dem_e) else (0.0, 0.0)
        self.accel_target = (lim_n, lim_e)
        return lim_n, lim_e

    def _attitude_and_climb(self, dt: float, demand: tuple[float, float], v_sp: np.ndarray, s: VehicleState,
                            wind_world: np.ndarray, takeoff: bool) -> tuple[np.ndarray, tuple]:
        """The attitude after the lean demand (target with ATC_INPUT_TC, body behind it), the climb rate shaped
        and lagged, and the world acceleration they give against the drag."""
        c = self.c
        lim_n, lim_e = demand
        k = min(1.0, dt / c.ATC_INPUT_TC)
        self.att_target[0] += (lim_n - self.att_target[0]) * k
        self.att_target[1] += (lim_e - self.att_target[1]) * k
        k = 1.0 if c.attitude_lag_s <= 0.0 else min(1.0, dt / c.attitude_lag_s)
        self.thrust[0] += (self.att_target[0] - self.thrust[0]) * k
        self.thrust[1] += (self.att_target[1] - self.thrust[1]) * k

        # Vertical: the climb rate shaped (shape_vel_accel), then lagged.
        jz, az_max = (TAKEOFF_JERK_MPS3, c.PILOT_ACCEL_Z / 100.0) if takeoff else (c.PSC_JERK_Z, c.WPNAV_ACCEL_Z / 100.0)
        self.vz_des += self.az_des * dt
        az_t = max(-az_max, min(az_max, sqrt_controller(v_sp[2] - self.vz_des, jz / az_max, jz, dt)))
        self.az_des += max(-jz * dt, min(jz * dt, az_t - self.az_des))
        az = (self.vz_des - s.v_world[2]) / max(c.climb_tau_s, dt)     # a lag shorter than dt: reached in one step

        vn, ve = float(s.v_world[0]), float(s.v_world[1])
        a = np.array([self.thrust[0] + c.drag_per_s * (wind_world[0] - vn),
                      self.thrust[1] + c.drag_per_s * (wind_world[1] - ve), az])
        return a, (self.thrust[0], self.thrust[1])


class _FirstOrderControl:
    """Velocity reached with one time constant; the tilt follows the acceleration."""

    def __init__(self, config: FirstOrderConfig):
        self.c = config

    def reset(self, s: VehicleState | None) -> None:
        pass                                   # no memory beyond the vehicle's own state

    def restart(self, s: VehicleState) -> None:
        pass                                   # nor a submode to initialise

    def step(self, dt: float, v_sp: np.ndarray, s: VehicleState, wind_world: np.ndarray,
             takeoff: bool = False, p_sp: tuple[float, float, float, float] | None = None,
             tilt_sp: tuple[float, float] | None = None) -> tuple[np.ndarray, tuple]:
        c = self.c
        if tilt_sp is not None:
            # The lean as asked (up to the tilt limit) against the drag; the body's tilt lags it (Multicopter).
            an, ae = _limit_length(*_tilt_to_world_accel(tilt_sp, s.yaw), GRAVITY_MPS2 * math.tan(c.tilt_max_rad))
            a = np.array([an + c.drag_per_s * (wind_world[0] - s.v_world[0]),
                          ae + c.drag_per_s * (wind_world[1] - s.v_world[1]),
                          (v_sp[2] - s.v_world[2]) / c.vertical_tau_s])
            return a, (an, ae)
        a = np.zeros(3)
        a[:2] = (c.gain * v_sp[:2] - s.v_world[:2]) / c.tau_s
        a[2] = (v_sp[2] - s.v_world[2]) / c.vertical_tau_s
        a_xy = math.hypot(a[0], a[1])
        a_lim = min(c.accel_max_mps2, GRAVITY_MPS2 * math.tan(c.tilt_max_rad))
        if a_xy > a_lim:
            a[:2] *= a_lim / a_xy
        # Wind pushes the airframe through drag; the velocity loop, being
        # proportional, leaves a steady offset of drag * tau * wind.
        a[:2] += c.drag_per_s * wind_world[:2]
        return a, (a[0], a[1])


class Multicopter:
    """Free-flight dynamics. `step` integrates one dt with the given command and wind."""

    def __init__(self, config: MulticopterConfig, state: VehicleState | None = None):
        self.config = config
        self.state = state or VehicleState()
        self._vmax_xy = config.horizontal_speed_limit_mps
        if config.model == "arducopter":
            self._control = _ArduCopterControl(config.arducopter)
            self._attitude_tau_s = 0.0         # the controller lags the tilt itself
        else:
            self._control = _FirstOrderControl(config.first_order)
            self._attitude_tau_s = config.first_order.attitude_tau_s
        # Whether the controller takes a horizontal position target (VehicleCommand.p_world_sp) itself.
        self.shapes_position_target = config.model == "arducopter"
        self.reset()

    def reset(self) -> None:
        """The autopilot's controller starts again from the vehicle's present motion (at lift-off)."""
        self._control.reset(self.state)
        self.lean_target_rad = 0.0

    def restart_controller(self) -> None:
        """GUIDED changed between velocity and position+velocity targets: ArduCopter initialises its position
        controller from the present motion (the first-order airframe has nothing to initialise)."""
        self._control.restart(self.state)

    def _setpoint(self, cmd: VehicleCommand) -> np.ndarray:
        c = self.config
        v_sp = np.array(cmd.v_world_sp, dtype=float)
        speed_xy = math.hypot(v_sp[0], v_sp[1])
        if speed_xy > self._vmax_xy:
            v_sp[:2] *= self._vmax_xy / speed_xy
        v_sp[2] = min(max(v_sp[2], -c.vmax_z_mps), c.vmax_z_mps)
        return v_sp

    def _run_control(self, dt: float, v_sp: np.ndarray, cmd: VehicleCommand, wind_world: np.ndarray):
        if not cmd.motors_on or cmd.ground_idle:
            self._control.reset(self.state)
            self.lean_target_rad = 0.0
            return np.array([0.0, 0.0, GRAVITY_MPS2]), (0.0, 0.0)   # unpowered: falls
        a, thrust_xy = self._control.step(dt, v_sp, self.state, wind_world, cmd.takeoff, cmd.p_world_sp, cmd.tilt_sp)
        self.lean_target_rad = math.atan2(math.hypot(thrust_xy[0], thrust_xy[1]), GRAVITY_MPS2)
        return a, thrust_xy

    def step_carried(self, dt: float, cmd: VehicleCommand, wind_world: np.ndarray) -> None:
        """A surface carries the airframe (the world moves it): the controller runs on all the same, so its
        targets and integrator move with the command, and `lean_target_rad` says what it asks for. On a
        moving deck ArduCopter's GUIDED position target follows the commanded velocity, not the deck; the
        gap winds the lean up to ANGLE_MAX while the body sits level (real SITL, ship at 1 m/s: the desired
        roll grew from 1 to 30 degrees in 4 s after contact)."""
        self._run_control(dt, self._setpoint(cmd), cmd, wind_world)

    def step(self, dt: float, cmd: VehicleCommand, wind_world: np.ndarray) -> None:
        c, s = self.config, self.state
        v_sp = self._setpoint(cmd)
        a, thrust_xy = self._run_control(dt, v_sp, cmd, wind_world)
        s.a_world = a
        s.v_world = s.v_world + a * dt
        s.p_world = s.p_world + s.v_world * dt

        # Tilt that produces the horizontal thrust, in the level frame: pitch
        # nose-down to accelerate forward, roll right to go right.
        a_fwd, a_right = world_to_level_xy(thrust_xy[0], thrust_xy[1], s.yaw)
        pitch_sp = -math.atan2(a_fwd, GRAVITY_MPS2)
        roll_sp = math.atan2(a_right * math.cos(pitch_sp), GRAVITY_MPS2)
        k = 1.0 if self._attitude_tau_s <= 0.0 else min(1.0, dt / self._attitude_tau_s)
        new_roll = s.roll + (roll_sp - s.roll) * k
        new_pitch = s.pitch + (pitch_sp - s.pitch) * k
        s.roll_rate, s.pitch_rate = (new_roll - s.roll) / dt, (new_pitch - s.pitch) / dt
        s.roll, s.pitch = new_roll, new_pitch

        rate_sp = min(max(cmd.yaw_rate_sp, -c.yaw_rate_max_radps), c.yaw_rate_max_radps)
        s.yaw_rate += (rate_sp - s.yaw_rate) * min(1.0, dt / c.yaw_tau_s)
        s.yaw = wrap_pi(s.yaw + s.yaw_rate * dt)

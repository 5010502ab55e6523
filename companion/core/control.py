"""Height-adaptive PI on each horizontal axis, and the vertical laws (section 3.3.1).

The gains follow eq. 7, K = Q exp(-T z), with z the height above the deck;
the paper's fit is Kp = 0.7 exp(-0.002 z) and Ki = 0.2 exp(-0.002 z). (Over
0-4 m these change by under 1 %, so the paper's height adaptation is nominal;
the form stays so that another fit can use it.) The error is the platform's
position relative to the UAV in the level frame (forward, right), so a
positive error asks for a positive velocity. The integral stops while the
output is saturated and is clamped to the output limit (anti-windup), only
errors inside `integral_zone_m` are integrated, and errors inside the
deadband count as zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ControlConfig:
    kp_q: float = 0.7              # eq. 7: Kp = kp_q * exp(-kp_t * z)
    kp_t: float = 0.002
    ki_q: float = 0.2              # eq. 7: Ki = ki_q * exp(-ki_t * z)
    ki_t: float = 0.002
    v_max_mps: float = 2.0         # horizontal command limit (the airframe's)
    deadband_m: float = 0.0
    integral_zone_m: float = math.inf  # integrate only errors smaller than this (the paper: all); a large error is
                                       # the P's and the feed-forward's, and its integral is an overshoot to come
    tracking_height_m: float = 4.0  # section 3.1: nominal height above the deck
    climb_mps: float = 1.0         # taking off and re-localizing (section 3.1)
    descent_high_mps: float = 0.3  # landing, above the switch height (section 3.3.1)
    descent_low_mps: float = 2.0   # landing, below it
    descent_switch_m: float = 0.7
    height_gain_per_s: float = 1.0  # holds the tracking height (P on the height error)
    vz_max_mps: float = 1.0
    # The deck's estimated velocity (Kalman filter, level frame) added to the PI's output, which then acts only on
    # what is left: without it a PI behind a velocity loop lags a turning deck by about a / Ki (not the paper's).
    feed_forward: bool = False
    # The feed-forward is the deck's velocity predicted to when the command takes effect: the frame's age (measured
    # per frame) plus these two, the link's delay and the vehicle's velocity response (its 63 % time). Only a
    # motion model with acceleration (prediction.motion_model) makes the prediction differ from now.
    lead_link_s: float = 0.0
    lead_response_s: float = 0.0
    # Heading alignment (not the paper's, which keeps its heading): turn towards the nearest side of the square
    # deck as detected (its tags, else its outline), so the drone lands square on it. A yaw rate, P on the angle.
    align_heading: bool = False
    yaw_gain_per_s: float = 1.0
    yaw_rate_max_radps: float = 0.5
    # The descent waits for the horizontal error (not the paper's, which descends at its rate whatever the error):
    # at full rate below descent_full_error_m, slowed linearly to a hold at descent_hold_error_m. A deck that
    # speeds up or turns opens an error the PI closes in a second or two; descending meanwhile ran the UAV off the
    # deck's edge (the square path's corners). inf: off.
    descent_full_error_m: float = math.inf
    descent_hold_error_m: float = math.inf
    # Below the height where the whole deck fits in the view, holding at descent_hold_error_m is blind: the deck
    # is clipped, its estimate goes stale and the error grows on into an abort. There the landing climbs at this
    # rate instead, with the controller on, until the error is back under the hold or the whole deck is in view
    # (then it holds). 0: hold (not the paper's, which has no gate). It starts only above descent_backoff_above_m
    # over the deck: lower, the vehicle's lag carries it onto the deck anyway (lockstep: a back-off begun 0.39 m
    # above still met the deck) and the camera sees too little of the deck to measure the error (ArduCopter
    # SITL, ship at 4 m/s: 0.30 m measured 0.20 m above the deck, 0.04 m true, and the climb took it off).
    descent_backoff_mps: float = 0.0
    descent_backoff_above_m: float = 0.4
    # Flying on attitude targets (mission.ekf_loss_attitude_landing: the EKF lost in the air): no velocity loop
    # under the command, so a PID of its own turns the deck's position and velocity relative to the UAV (level
    # frame, from the camera alone) into a lean: acceleration = kp e + kd de/dt + ki integral(e), at most
    # attitude_tilt_max_rad of lean. The climb goes out as ArduCopter's GUIDED_NOGPS reads the thrust: 0.5 none,
    # 1 at WPNAV_SPEED_UP, 0 down at WPNAV_SPEED_DN (set these two to the autopilot's).
    attitude_kp_per_s2: float = 1.44          # natural frequency 1.2 rad/s ...
    attitude_kd_per_s: float = 1.92           # ... damping 0.8
    attitude_ki_per_s3: float = 1.0           # the drag of flying the deck's speed, the wind (real SITL, ship at 1 m/s
                                              # on its 12 m circle: touchdown 0.096-0.097 m off, 0.110-0.132 at 0.3)
    attitude_i_max_mps2: float = 1.0
    attitude_tilt_max_rad: float = math.radians(12.0)
    attitude_speed_up_mps: float = 2.5        # WPNAV_SPEED_UP (ArduCopter's default, cm/s / 100)
    attitude_speed_down_mps: float = 1.5      # WPNAV_SPEED_DN

    def __post_init__(self) -> None:
        if not 0.0 < self.attitude_tilt_max_rad < math.pi / 4:
            raise ValueError(f"control.attitude_tilt_max_rad: must be in (0, pi/4), got {self.attitude_tilt_max_rad!r}")
        for name in ("attitude_speed_up_mps", "attitude_speed_down_mps"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"control.{name}: must be a positive speed, got {getattr(self, name)!r}")
        for name in ("attitude_kp_per_s2", "attitude_kd_per_s", "attitude_ki_per_s3", "attitude_i_max_mps2"):
            if not 0.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"control.{name}: must be 0 or more, got {getattr(self, name)!r}")
        if not 0.0 <= self.descent_backoff_mps < math.inf:
            raise ValueError(f"control.descent_backoff_mps: must be a rate >= 0 (0: hold), "
                             f"got {self.descent_backoff_mps!r}")
        if not 0.0 <= self.descent_backoff_above_m < math.inf:
            raise ValueError(f"control.descent_backoff_above_m: must be a height >= 0, "
                             f"got {self.descent_backoff_above_m!r}")
        if not 0.0 < self.descent_full_error_m <= self.descent_hold_error_m:
            raise ValueError(f"control.descent_full_error_m, descent_hold_error_m: need 0 < full <= hold "
                             f"(.inf: off), got {self.descent_full_error_m!r}, {self.descent_hold_error_m!r}")
        if not self.integral_zone_m > 0.0:
            raise ValueError(f"control.integral_zone_m: must be > 0 (.inf integrates every error), "
                             f"got {self.integral_zone_m!r}")


@dataclass
class _Axis:
    integral: float = 0.0


class HeightAdaptivePI:
    """One PI per horizontal axis; `step` is given the time step, never reads a clock."""

    def __init__(self, config: ControlConfig):
        self.config = config
        self._axes = (_Axis(), _Axis())

    def reset(self) -> None:
        for a in self._axes:
            a.integral = 0.0

    def gains(self, z_m: float) -> tuple[float, float]:
        c = self.config
        return c.kp_q * math.exp(-c.kp_t * z_m), c.ki_q * math.exp(-c.ki_t * z_m)   # eq. 7

    def step(self, error_level: tuple[float, float], z_m: float, dt: float) -> tuple[float, float]:
        """Velocity command (forward, right) in m/s for the error (forward, right) in m."""
        c = self.config
        kp, ki = self.gains(max(z_m, 0.0))
        out = []
        for axis, e in zip(self._axes, error_level):
            if abs(e) <= c.deadband_m:
                e = 0.0
            # Anti-windup: no integration while the output is saturated in the
            # error's direction, and the integral term alone never exceeds the limit.
            saturated = abs(kp * e + ki * axis.integral) >= c.v_max_mps and (kp * e + ki * axis.integral) * e > 0
            if not saturated and abs(e) < c.integral_zone_m:
                axis.integral += e * dt
            if ki > 0:
                limit = c.v_max_mps / ki
                axis.integral = min(max(axis.integral, -limit), limit)
            u = kp * e + ki * axis.integral                                        # eq. 4, Kd = 0
            out.append(min(max(u, -c.v_max_mps), c.v_max_mps))
        # Keep the command's direction when the pair exceeds the horizontal limit.
        n = math.hypot(*out)
        if n > c.v_max_mps:
            out = [u * c.v_max_mps / n for u in out]
        return out[0], out[1]


GRAVITY_MPS2 = 9.80665


class AttitudeLaw:
    """The lean that brings the UAV over the deck without a velocity loop (ControlConfig.attitude_*); `step` is
    given the time step, never reads a clock."""

    def __init__(self, config: ControlConfig):
        self.config = config
        self._integral = [0.0, 0.0]

    def reset(self) -> None:
        self._integral = [0.0, 0.0]

    def step(self, error_level: tuple[float, float], rate_level: tuple[float, float], dt: float
             ) -> tuple[float, float]:
        """Roll and pitch (rad; pitch nose down to go forward) for the deck at error_level (forward, right; m)
        from the UAV, moving at rate_level (m/s) relative to it."""
        c = self.config
        i_max = c.attitude_i_max_mps2
        accel = []
        for axis, (e, de) in enumerate(zip(error_level, rate_level)):
            self._integral[axis] = min(max(self._integral[axis] + c.attitude_ki_per_s3 * e * dt, -i_max), i_max)
            accel.append(c.attitude_kp_per_s2 * e + c.attitude_kd_per_s * de + self._integral[axis])
        a_fwd, a_right = limit_length(accel[0], accel[1], GRAVITY_MPS2 * math.tan(c.attitude_tilt_max_rad))
        pitch = -math.atan2(a_fwd, GRAVITY_MPS2)
        roll = math.atan2(a_right * math.cos(pitch), GRAVITY_MPS2)
        return roll, pitch


def climb_thrust(config: ControlConfig, vz_mps: float) -> float:
    """The thrust that asks GUIDED_NOGPS for the down velocity vz_mps (its climb-rate reading), within 0..1."""
    speed = config.attitude_speed_down_mps if vz_mps > 0.0 else config.attitude_speed_up_mps
    return min(max(0.5 - vz_mps / (2.0 * speed), 0.0), 1.0)


def limit_length(x: float, y: float, limit: float) -> tuple[float, float]:
    """The pair no longer than limit, its direction kept."""
    n = math.hypot(x, y)
    return (x, y) if n <= limit else (x * limit / n, y * limit / n)


def hold_height_vz(config: ControlConfig, height_m: float, target_m: float) -> float:
    """Down velocity that brings the height to target (positive is down)."""
    vz = config.height_gain_per_s * (height_m - target_m)
    return min(max(vz, -config.vz_max_mps), config.vz_max_mps)


def landing_vz(config: ControlConfig, range_m: float, error_m: float | None = None) -> float:
    """Section 3.3.1: descend slowly while the whole deck is in view, fast for the last part; slowed, down to a
    hold, while the horizontal error error_m (if known) is above descent_full_error_m."""
    vz = config.descent_high_mps if range_m > config.descent_switch_m else config.descent_low_mps
    return vz * descent_share(config, error_m)


def descent_share(config: ControlConfig, error_m: float | None) -> float:
    """The share of the descent rate the horizontal error allows: 1 at or below descent_full_error_m, 0 at or
    above descent_hold_error_m, linear between (1 when the error is unknown or the gate is off)."""
    full, hold = config.descent_full_error_m, config.descent_hold_error_m
    if error_m is None or error_m <= full:
        return 1.0
    if error_m >= hold:
        return 0.0
    return (hold - error_m) / (hold - full)

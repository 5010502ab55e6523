"""Multicopter dynamics: velocity setpoints tracked with a first-order lag.

This is the vehicle as the autopilot's velocity controller leaves it: the
commanded velocity is reached with time constant `tau_s` (an AR.Drone-class
quad responds in a few tenths of a second), horizontal acceleration is
limited, and the body tilts to produce that acceleration, so the camera, which
is fixed to the body, looks where the tilt points it. Contact with the deck or
the ground is resolved by the world, not here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_mock.sim.frames import world_to_level_xy, wrap_pi

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class MulticopterConfig:
    tau_s: float = 0.35            # velocity-loop time constant (AR.Drone-class)
    vertical_tau_s: float = 0.3
    accel_max_mps2: float = 3.0    # horizontal acceleration limit
    vmax_xy_mps: float = 2.0       # tum_simulator's horizontal limit
    vmax_z_mps: float = 5.0        # tum_simulator's vertical limit
    tilt_max_rad: float = math.radians(20.0)
    attitude_tau_s: float = 0.08   # attitude follows the demanded tilt with this lag
    yaw_rate_max_radps: float = math.radians(100.0)
    yaw_tau_s: float = 0.15
    drag_per_s: float = 0.3        # how strongly wind pushes the airframe (1/s)


@dataclass(frozen=True)
class VehicleCommand:
    """What the autopilot asks of the airframe for one step."""

    v_world_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rate_sp: float = 0.0
    motors_on: bool = False        # spinning enough to fly (not idle, not disarmed)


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


class Multicopter:
    """Free-flight dynamics. `step` integrates one dt with the given command and wind."""

    def __init__(self, config: MulticopterConfig, state: VehicleState | None = None):
        self.config = config
        self.state = state or VehicleState()

    def step(self, dt: float, cmd: VehicleCommand, wind_world: np.ndarray) -> None:
        c, s = self.config, self.state
        v_sp = np.array(cmd.v_world_sp, dtype=float)
        speed_xy = math.hypot(v_sp[0], v_sp[1])
        if speed_xy > c.vmax_xy_mps:
            v_sp[:2] *= c.vmax_xy_mps / speed_xy
        v_sp[2] = min(max(v_sp[2], -c.vmax_z_mps), c.vmax_z_mps)

        a = np.zeros(3)
        a[:2] = (v_sp[:2] - s.v_world[:2]) / c.tau_s
        a[2] = (v_sp[2] - s.v_world[2]) / c.vertical_tau_s
        a_xy = math.hypot(a[0], a[1])
        a_lim = min(c.accel_max_mps2, GRAVITY_MPS2 * math.tan(c.tilt_max_rad))
        if a_xy > a_lim:
            a[:2] *= a_lim / a_xy
        # Wind pushes the airframe through drag; the velocity loop, being
        # proportional, leaves a steady offset of drag * tau * wind.
        a[:2] += c.drag_per_s * wind_world[:2]
        if not cmd.motors_on:
            a = np.array([0.0, 0.0, GRAVITY_MPS2])  # unpowered: falls

        s.a_world = a
        s.v_world = s.v_world + a * dt
        s.p_world = s.p_world + s.v_world * dt

        # Tilt that produces the horizontal acceleration (thrust vector), in the
        # level frame: pitch nose-down to accelerate forward, roll right to go right.
        a_fwd, a_right = world_to_level_xy(a[0], a[1], s.yaw)
        pitch_sp = -math.atan2(a_fwd, GRAVITY_MPS2)
        roll_sp = math.atan2(a_right * math.cos(pitch_sp), GRAVITY_MPS2)
        k = min(1.0, dt / c.attitude_tau_s)
        new_roll = s.roll + (roll_sp - s.roll) * k
        new_pitch = s.pitch + (pitch_sp - s.pitch) * k
        s.roll_rate, s.pitch_rate = (new_roll - s.roll) / dt, (new_pitch - s.pitch) / dt
        s.roll, s.pitch = new_roll, new_pitch

        rate_sp = min(max(cmd.yaw_rate_sp, -c.yaw_rate_max_radps), c.yaw_rate_max_radps)
        s.yaw_rate += (rate_sp - s.yaw_rate) * min(1.0, dt / c.yaw_tau_s)
        s.yaw = wrap_pi(s.yaw + s.yaw_rate * dt)

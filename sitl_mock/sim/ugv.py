"""The ground vehicle carrying the landing platform: unicycle kinematics.

The UGV is driven with a forward speed v and a yaw rate w. Its wheels slip, so
the circle it drives is larger than v / w (the paper saw 12 m instead of 10 m
at (0.5 m/s, 0.05 rad/s)): the effective yaw rate is w / slip_factor. It also
drifts slowly sideways (a random walk of the lateral velocity), so successive
circles are centred in different places, as in the paper's Figure 11.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_mock.sim.frames import wrap_pi
from sitl_mock.sim.platform import PlatformPose

TRAJECTORIES = ("stationary", "linear", "circular", "square", "back_and_forth", "random")


@dataclass(frozen=True)
class UgvConfig:
    trajectory: str = "circular"
    v_mps: float = 0.5
    w_radps: float = 0.05
    slip_factor: float = 1.2           # driven radius = slip_factor * v / w
    drift_std_mps: float = 0.02        # stationary std of the lateral drift velocity
    drift_tau_s: float = 60.0          # correlation time of the drift
    accel_max_mps2: float = 0.5        # a real UGV does not change speed at once
    yaw_accel_max_radps2: float = 0.5
    start_s: float = 0.0               # the UGV stands still before this time
    square_side_m: float = 10.0
    back_and_forth_m: float = 10.0
    random_segment_max_s: float = 10.0  # random: segments last U(0, this)
    start_north: float = 0.0
    start_east: float = 0.0
    start_yaw: float = 0.0

    def __post_init__(self) -> None:
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"ugv.trajectory: {self.trajectory!r} is not one of {', '.join(TRAJECTORIES)}")
        if self.slip_factor <= 0:
            raise ValueError(f"ugv.slip_factor: {self.slip_factor} must be > 0")


@dataclass
class UgvState:
    north: float
    east: float
    yaw: float
    v_mps: float = 0.0                 # forward speed actually driven
    w_radps: float = 0.0               # yaw rate actually turned (after slip)
    drift_mps: float = 0.0             # lateral drift velocity


class Ugv:
    """Drives one of the trajectories; `step(t, dt)` advances it to t + dt."""

    def __init__(self, config: UgvConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.state = UgvState(config.start_north, config.start_east, config.start_yaw)
        self._segment_end_s = 0.0
        self._segment_cmd = (0.0, 0.0)

    def pose(self, height_m: float) -> PlatformPose:
        s = self.state
        return PlatformPose(s.north, s.east, s.yaw, height_m)

    def v_world(self) -> np.ndarray:
        """Velocity of the deck centre, world NED."""
        s = self.state
        c, sn = math.cos(s.yaw), math.sin(s.yaw)
        # Drift comes from the wheels slipping, so a standing UGV does not drift.
        lateral = s.drift_mps * min(1.0, abs(s.v_mps) / max(self.config.v_mps, 1e-6))
        return np.array([c * s.v_mps - sn * lateral, sn * s.v_mps + c * lateral, 0.0])

    def command(self, t: float) -> tuple[float, float]:
        """(v, w) the driver asks for at time t, before slip."""
        c = self.config
        if t < c.start_s or c.trajectory == "stationary":
            return 0.0, 0.0
        tt = t - c.start_s
        if c.trajectory == "linear":
            return c.v_mps, 0.0
        if c.trajectory == "circular":
            return c.v_mps, c.w_radps
        if c.trajectory == "square":
            side_s = c.square_side_m / c.v_mps
            turn_s = (math.pi / 2) / abs(c.w_radps) * c.slip_factor if c.w_radps else 0.0
            phase = tt % (side_s + turn_s)
            return (c.v_mps, 0.0) if phase < side_s else (0.0, math.copysign(abs(c.w_radps), c.w_radps or 1.0))
        if c.trajectory == "back_and_forth":
            leg_s = c.back_and_forth_m / c.v_mps
            return (c.v_mps if int(tt // leg_s) % 2 == 0 else -c.v_mps), 0.0
        # random: segments of random v in [0, v] and w in [-w, w] lasting U(0, max) s
        if t >= self._segment_end_s:
            self._segment_end_s = t + self.rng.uniform(0.0, c.random_segment_max_s)
            self._segment_cmd = (self.rng.uniform(0.0, c.v_mps), self.rng.uniform(-c.w_radps, c.w_radps))
        return self._segment_cmd

    def step(self, t: float, dt: float) -> None:
        c, s = self.config, self.state
        v_cmd, w_cmd = self.command(t)
        w_cmd /= c.slip_factor
        dv = min(max(v_cmd - s.v_mps, -c.accel_max_mps2 * dt), c.accel_max_mps2 * dt)
        dw = min(max(w_cmd - s.w_radps, -c.yaw_accel_max_radps2 * dt), c.yaw_accel_max_radps2 * dt)
        s.v_mps += dv
        s.w_radps += dw
        if c.drift_std_mps > 0 and s.v_mps != 0.0:
            # Ornstein-Uhlenbeck lateral drift while driving.
            a = dt / c.drift_tau_s
            s.drift_mps += -a * s.drift_mps + c.drift_std_mps * math.sqrt(2 * a) * self.rng.standard_normal()
        v = self.v_world()
        s.north += v[0] * dt
        s.east += v[1] * dt
        s.yaw = wrap_pi(s.yaw + s.w_radps * dt)

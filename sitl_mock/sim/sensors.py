"""What the autopilot's sensors report: noisy, sampled at their own rates.

Everything here draws noise from the world's seeded generator at fixed sample
times, so a run is reproducible whatever telemetry a client asks for. Injected
faults (rangefinder dropouts and spikes, an unhealthy EKF, GPS glitches, battery
sag: sitl_mock/sim/faults.py) come from their own generator, so a run with faults
draws the same noise as one without.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_mock.sim.faults import SensorFaultModel
from sitl_mock.sim.frames import rot_world_body
from sitl_mock.sim.platform import PlatformConfig, PlatformPose
from sitl_mock.sim.vehicle import GRAVITY_MPS2, VehicleState


@dataclass(frozen=True)
class SensorConfig:
    rangefinder_rate_hz: float = 10.0
    # ArduPilot's default RNGFND1_MIN, and many lidars': the last centimetres cannot be measured. Below it
    # DISTANCE_SENSOR carries what ArduPilot's SITL sends: the distance itself (0 on the deck) under min_distance.
    rangefinder_min_m: float = 0.2
    rangefinder_mount_m: float = 0.0        # the sensor's height above the skids (SITL's reads 0 on the deck)
    rangefinder_max_m: float = 10.0
    rangefinder_noise_m: float = 0.02
    imu_rate_hz: float = 50.0
    accel_noise_mps2: float = 0.35          # tum_simulator's per-axis accelerometer noise
    gyro_noise_radps: float = 0.01
    attitude_noise_rad: float = math.radians(0.3)
    ekf_pos_noise_m: float = 0.03
    ekf_vel_noise_mps: float = 0.05
    ekf_drift_m_per_sqrt_s: float = 0.005   # random walk of the EKF's position error
    ekf_aiding_timeout_s: float = 8.0       # without a horizontal position this long, the EKF stops aiding and no
                                            # local position is published (real SITL, GPS off: "EKF3 IMU0 stopped
                                            # aiding" and the last LOCAL_POSITION_NED 7.9 s after the flags went)
    battery_capacity_mah: float = 5000.0
    battery_cells: int = 3
    current_flying_a: float = 12.0
    current_idle_a: float = 0.4


@dataclass(frozen=True)
class RangeReading:
    t: float
    distance_m: float          # along the beam, >= 0; clamped to the maximum, not to the minimum
    in_range: bool             # between the minimum and the maximum
    on_deck: bool              # ground truth of what the beam hit (not sent on the wire)


@dataclass(frozen=True)
class ImuReading:
    t: float
    accel_body_mps2: tuple[float, float, float]   # specific force, FRD (reads -g on z at rest)
    gyro_body_radps: tuple[float, float, float]


@dataclass(frozen=True)
class AttitudeReading:
    t: float
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True)
class EkfReading:
    """Local position and velocity as the EKF reports them, relative to the EKF origin, and its health."""

    t: float
    p_local: tuple[float, float, float]
    v_local: tuple[float, float, float]
    position_ok: bool = True        # EKF_STATUS_REPORT's horizontal position flags
    variance: float = 0.05          # its variances, scaled as ArduPilot's (FS_EKF_THRESH 0.8 by default)
    aiding: bool = True             # False: stopped aiding, no local position published (SensorConfig)


EKF_HEALTHY_VARIANCE = 0.05
# Every solution ArduCopter reports for a good GPS-free local fix; an unhealthy EKF loses the horizontal position.
_EKF_ALWAYS = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_VERT_ABS
_EKF_POSITION = (mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_PRED_POS_HORIZ_REL
                 | mavlink.EKF_PRED_POS_HORIZ_ABS)


def gps_fix(faults: SensorFaultModel, t: float) -> tuple[int, int]:
    """GPS_RAW_INT's fix type and satellites: a 3D fix with 10, NO_FIX with 3 during a GPS loss (the real SITL's
    with SIM_GPS1_ENABLE 0, within 0.5 s)."""
    return (mavlink.GPS_FIX_TYPE_NO_FIX, 3) if faults.gps_lost(t) else (mavlink.GPS_FIX_TYPE_3D_FIX, 10)


def ekf_status_flags(ekf: EkfReading) -> int:
    """EKF_STATUS_REPORT's flags for a reading."""
    return _EKF_ALWAYS | (_EKF_POSITION if ekf.position_ok else 0)


@dataclass(frozen=True)
class BatteryReading:
    t: float
    voltage_v: float
    current_a: float
    consumed_mah: float
    remaining_pct: int


@dataclass
class Sensors:
    """Latest reading of each sensor; `sample` is called by the world every step."""

    config: SensorConfig
    ekf_origin_world: np.ndarray
    rng: np.random.Generator
    range: RangeReading | None = None
    imu: ImuReading | None = None
    attitude: AttitudeReading | None = None
    ekf: EkfReading | None = None
    battery: BatteryReading | None = None
    faults: SensorFaultModel | None = None
    _ekf_drift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _position_lost_since: float | None = None
    _consumed_mah: float = 0.0
    _next_range_t: float = 0.0
    _next_imu_t: float = 0.0

    def sample(self, t: float, dt: float, v: VehicleState, deck: PlatformPose,
               platform: PlatformConfig, flying: bool, armed: bool) -> None:
        c = self.config
        current = c.current_flying_a if flying else (c.current_idle_a if armed else 0.1)
        self._consumed_mah += current * dt / 3.6
        if t + 1e-9 >= self._next_range_t:
            self._next_range_t = t + 1.0 / c.rangefinder_rate_hz
            if self.faults is None or not self.faults.range_dropped_at(t):
                self.range = self._rangefinder(t, v, deck, platform)
        if t + 1e-9 >= self._next_imu_t:
            period = 1.0 / c.imu_rate_hz
            self._next_imu_t = t + period
            self._sample_imu_attitude_ekf(t, period, v)
            self.battery = self._battery(t, current)

    def _rangefinder(self, t: float, v: VehicleState, deck: PlatformPose,
                     platform: PlatformConfig) -> RangeReading:
        # A single ray along body down: it hits the deck top if it meets it
        # inside the footprint, else the ground, so the reading jumps by the
        # deck height at the edge, as a real downward sonar's does.
        c = self.config
        d_world = rot_world_body(v.roll, v.pitch, v.yaw)[:, 2]
        on_deck = False
        dist = math.inf
        if d_world[2] > 1e-6:
            top_z = -deck.height_m
            if v.p_world[2] <= top_z:          # resting on the deck counts: it reads ~0
                s = (top_z - v.p_world[2]) / d_world[2]
                hit = v.p_world + s * d_world
                if deck.contains(hit[0], hit[1], platform.size_m):
                    on_deck, dist = True, s
            if not on_deck:
                dist = max(0.0, -v.p_world[2]) / d_world[2]
        dist = max(0.0, dist + c.rangefinder_mount_m + c.rangefinder_noise_m * self.rng.standard_normal())
        if self.faults is not None:
            dist = self.faults.range_m(t, dist)
        in_range = c.rangefinder_min_m <= dist <= c.rangefinder_max_m
        return RangeReading(t, min(dist, c.rangefinder_max_m), in_range, on_deck)

    def _sample_imu_attitude_ekf(self, t: float, period: float, v: VehicleState) -> None:
        c, rng = self.config, self.rng
        R = rot_world_body(v.roll, v.pitch, v.yaw)
        f_body = R.T @ (v.a_world - np.array([0.0, 0.0, GRAVITY_MPS2]))
        f_body = f_body + c.accel_noise_mps2 * rng.standard_normal(3)
        gyro = np.array([v.roll_rate, v.pitch_rate, v.yaw_rate]) + c.gyro_noise_radps * rng.standard_normal(3)
        self.imu = ImuReading(t, tuple(f_body), tuple(gyro))
        att = c.attitude_noise_rad * rng.standard_normal(3)
        self.attitude = AttitudeReading(t, v.roll + att[0], v.pitch + att[1], v.yaw + att[2], *gyro)
        self._ekf_drift = self._ekf_drift + c.ekf_drift_m_per_sqrt_s * math.sqrt(period) * rng.standard_normal(3)
        p = v.p_world - self.ekf_origin_world + self._ekf_drift + c.ekf_pos_noise_m * rng.standard_normal(3)
        vel = v.v_world + c.ekf_vel_noise_mps * rng.standard_normal(3)
        healthy, position_ok = True, True
        if self.faults is not None:
            p = p + self.faults.ekf_error_m(t, period)
            healthy = not self.faults.ekf_unhealthy(t)
            position_ok = healthy and not self.faults.ekf_position_lost(t)
        if position_ok:
            self._position_lost_since = None
        elif self._position_lost_since is None:
            self._position_lost_since = t
        aiding = self._position_lost_since is None or t - self._position_lost_since < c.ekf_aiding_timeout_s
        self.ekf = EkfReading(t, tuple(p), tuple(vel), position_ok,
                              EKF_HEALTHY_VARIANCE if healthy else self.faults.ekf.variance, aiding)

    def _battery(self, t: float, current_a: float) -> BatteryReading:
        c = self.config
        remaining = max(0.0, 1.0 - self._consumed_mah / c.battery_capacity_mah)
        # Resting voltage 3.5-4.2 V per cell, linear in charge, with a sag under load.
        volts = c.battery_cells * (3.5 + 0.7 * remaining) - 0.01 * current_a
        sag_v, sag_pct = self.faults.battery_sag(t) if self.faults is not None else (0.0, 0.0)
        return BatteryReading(t, volts - sag_v, current_a, self._consumed_mah,
                              max(0, int(round(100 * remaining - sag_pct))))

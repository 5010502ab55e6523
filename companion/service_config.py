"""Settings of the flight service (`companion run`): the link, the camera, safety and logs.

The core's settings live next to the core's code; these are the shell's. They
are part of the one configuration (`CompanionConfig.service`), so a YAML file
sets both, and `companion check-config` validates both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from companion.camera import CameraSourceConfig

# Modes the service may leave the vehicle in when it stops commanding. RTL is not among them: ArduCopter's
# home is where the vehicle armed, and the platform has moved on since (a real hazard on a moving deck).
HOLD_MODES = ("BRAKE", "LOITER", "LAND")


def _positive(name: str, value: float) -> None:
    if not 0.0 < value < math.inf:
        raise ValueError(f"{name}: must be a positive number, got {value!r}")


@dataclass(frozen=True)
class LinkSettings:
    connect: str = "tcp:127.0.0.1:5760"       # pymavlink/MAVProxy form; `--connect` overrides it
    component_id: int = 191                   # MAV_COMP_ID_ONBOARD_COMPUTER
    setpoint_rate_hz: float = 20.0            # velocity setpoints resent at this rate while in control
    setpoint_hold_s: float = 0.5              # a setpoint older than this is replaced by a stop
    heartbeat_timeout_s: float = 3.0          # no autopilot heartbeat for this long: link lost
    connect_timeout_s: float = 60.0           # give up (exit 1, systemd restarts us) after this long
    ack_timeout_s: float = 1.0
    command_attempts: int = 3

    def __post_init__(self) -> None:
        if not 1 <= self.component_id <= 255:
            raise ValueError(f"component_id: must be 1..255, got {self.component_id}")
        if not self.setpoint_rate_hz >= 10.0:
            raise ValueError(f"setpoint_rate_hz: must be >= 10 (GUIDED wants a steady stream), "
                             f"got {self.setpoint_rate_hz}")
        for name in ("setpoint_hold_s", "heartbeat_timeout_s", "connect_timeout_s", "ack_timeout_s"):
            _positive(name, getattr(self, name))
        if self.command_attempts < 1:
            raise ValueError(f"command_attempts: must be >= 1, got {self.command_attempts}")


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

    def __post_init__(self) -> None:
        if self.hold_mode not in HOLD_MODES:
            raise ValueError(f"hold_mode: {self.hold_mode!r} is not one of {', '.join(HOLD_MODES)} "
                             "(RTL would fly to where the vehicle armed, not to the platform)")
        if not 0.0 <= self.battery_low_pct < 100.0:
            raise ValueError(f"battery_low_pct: must be 0..100, got {self.battery_low_pct}")
        for name in ("camera_hold_after_s", "max_heartbeat_age_s", "max_position_age_s", "max_range_age_s",
                     "max_frame_age_s"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class LogSettings:
    folder: str = "logs"                      # flight logs; `--log-dir` overrides it
    max_bytes_per_flight: int = 50_000_000
    max_total_bytes: int = 500_000_000        # the oldest flights are deleted to stay under this
    record_max_bytes: int = 2_000_000_000     # `--record`: frames and telemetry, at most this much
    status_rate_hz: float = 5.0               # NAMED_VALUE_FLOAT of the tracking error to the ground station

    def __post_init__(self) -> None:
        for name in ("max_bytes_per_flight", "max_total_bytes", "record_max_bytes", "status_rate_hz"):
            _positive(name, getattr(self, name))
        if self.max_total_bytes < self.max_bytes_per_flight:
            raise ValueError(f"max_total_bytes: {self.max_total_bytes} is below max_bytes_per_flight "
                             f"({self.max_bytes_per_flight})")


@dataclass(frozen=True)
class ServiceConfig:
    link: LinkSettings = field(default_factory=LinkSettings)
    camera: CameraSourceConfig = field(default_factory=CameraSourceConfig)
    safety: SafetySettings = field(default_factory=SafetySettings)
    log: LogSettings = field(default_factory=LogSettings)

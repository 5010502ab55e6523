"""Settings of the flight service (`companion run`): the link, the camera, safety and logs.

The core's settings live next to the core's code (safety is the supervisor's); the rest are the shell's. They
are part of the one configuration (`CompanionConfig.service`), so a YAML file
sets both, and `companion check-config` validates both.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from companion.camera import CameraSourceConfig
from companion.core.autopilot_profile import AUTOPILOT_CHOICES, PROFILES
from companion.core.config import require_positive
from companion.core.supervisor import SafetySettings
from companion.mavlink.connection import DEFAULT_COMPONENT, DEFAULT_CONNECTION
from companion.mavlink.signing import SigningSettings


@dataclass(frozen=True)
class LinkSettings:
    # pymavlink/MAVProxy form; `--connect` overrides it. Empty: the autopilot's default, PX4's onboard link
    # (udpin:0.0.0.0:14540) with `autopilot: px4`, else the simulator's and ArduPilot SITL's first port.
    connect: str = ""
    autopilot: str = "auto"                   # auto (the HEARTBEAT's autopilot field), ardupilot or px4
    component_id: int = DEFAULT_COMPONENT
    setpoint_rate_hz: float = 20.0            # velocity setpoints resent at this rate while in control
    setpoint_hold_s: float = 0.5              # a setpoint older than this is replaced by a stop
    heartbeat_timeout_s: float = 5.0          # no autopilot heartbeat for this long: link lost (5 missed at 1 Hz)
    connect_timeout_s: float = 60.0           # give up (exit 1, systemd restarts us) after this long
    ack_timeout_s: float = 1.0
    command_attempts: int = 3
    signing: SigningSettings | None = None    # MAVLink 2 signing; absent: off (README "Signing")

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOT_CHOICES:
            raise ValueError(f"autopilot: {self.autopilot!r} is not one of {', '.join(AUTOPILOT_CHOICES)}")
        if not self.connect:
            default = PROFILES[self.autopilot].default_connection if self.autopilot in PROFILES else DEFAULT_CONNECTION
            object.__setattr__(self, "connect", default)
        if not 1 <= self.component_id <= 255:
            raise ValueError(f"component_id: must be 1..255, got {self.component_id}")
        if not self.setpoint_rate_hz >= 10.0:
            raise ValueError(f"setpoint_rate_hz: must be >= 10 (GUIDED wants a steady stream), "
                             f"got {self.setpoint_rate_hz}")
        for name in ("setpoint_hold_s", "heartbeat_timeout_s", "connect_timeout_s", "ack_timeout_s"):
            require_positive(name, getattr(self, name))
        if self.command_attempts < 1:
            raise ValueError(f"command_attempts: must be >= 1, got {self.command_attempts}")


@dataclass(frozen=True)
class LogSettings:
    folder: str = "logs"                      # flight logs; `--log-dir` overrides it
    max_bytes_per_flight: int = 50_000_000
    max_total_bytes: int = 500_000_000        # the oldest flights are deleted to stay under this
    record_max_bytes: int = 2_000_000_000     # `--record`: frames and telemetry, at most this much
    status_rate_hz: float = 5.0               # NAMED_VALUE_FLOAT of the tracking error to the ground station
    health_period_s: float = 600.0            # a "health:" line (tasks, memory, frames) this often, wall clock

    def __post_init__(self) -> None:
        for name in ("max_bytes_per_flight", "max_total_bytes", "record_max_bytes", "status_rate_hz",
                     "health_period_s"):
            require_positive(name, getattr(self, name))
        if self.max_total_bytes < self.max_bytes_per_flight:
            raise ValueError(f"max_total_bytes: {self.max_total_bytes} is below max_bytes_per_flight "
                             f"({self.max_bytes_per_flight})")


@dataclass(frozen=True)
class ServiceConfig:
    link: LinkSettings = field(default_factory=LinkSettings)
    camera: CameraSourceConfig = field(default_factory=CameraSourceConfig)
    safety: SafetySettings = field(default_factory=SafetySettings)
    log: LogSettings = field(default_factory=LogSettings)

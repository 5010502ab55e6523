"""A scenario: everything that sets up one simulated world (the YAML files are read by `sitl_mock.lab.scenarios`).

The sections `world` (with `vehicle`, `ugv`, `platform`, `sensors`, `wind`),
`autopilot` and `camera` each map onto the dataclass of the same name; `faults` (link, camera, sensor and
air faults to inject, sitl_mock/sim/faults.py) onto `Faults`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from sitl_mock.sim.autopilot import AutopilotConfig
from sitl_mock.sim.camera import CameraConfig
from sitl_mock.sim.faults import Faults
from sitl_mock.sim.world import WorldConfig


@dataclass(frozen=True)
class Scenario:
    world: WorldConfig = field(default_factory=WorldConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    faults: Faults = field(default_factory=Faults)

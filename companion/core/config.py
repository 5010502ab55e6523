"""The core's configuration: one typed object for detection, geometry, control, the mission and the supervisor.

The shell loads YAML into it (`companion.config.load_config`, which adds the
service's own settings); the core receives the typed object and never reads
files. `config/default.yaml` is the project's best, `config/paper.yaml`
reproduces the paper as written.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from companion.core.control import ControlConfig
from companion.core.cycle_mission import CycleConfig
from companion.core.detection import DetectionConfig
from companion.core.geometry import CameraModel
from companion.core.height import HeightConfig
from companion.core.markers import MarkerConfig
from companion.core.measurement import MeasurementConfig
from companion.core.mission import MissionConfig
from companion.core.prediction import PredictionConfig


def require_positive(name: str, value: float) -> None:
    """For settings' __post_init__: a finite number above zero, or a ValueError naming the key."""
    if not 0.0 < value < math.inf:
        raise ValueError(f"{name}: must be a positive number, got {value!r}")


@dataclass(frozen=True)
class CoreConfig:
    """Everything the core needs."""

    platform_size_m: float = 1.0
    camera: CameraModel = field(default_factory=CameraModel)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    markers: MarkerConfig = field(default_factory=MarkerConfig)   # the deck's tags (detection.mode marker, fused)
    height: HeightConfig = field(default_factory=HeightConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    cycles: CycleConfig = field(default_factory=CycleConfig)

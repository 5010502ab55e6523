"""The companion's configuration: one typed object for the whole core.

`config/default.yaml` is the project's best, `config/paper.yaml` reproduces
the paper as written. The shell loads one of them once (`load_config`) and
hands the typed object to the core, which never reads files.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from companion.config_loader import ConfigError, build, read_yaml
from companion.control import ControlConfig
from companion.cycle_mission import CycleConfig
from companion.detection import DetectionConfig
from companion.geometry import CameraModel
from companion.height import HeightConfig
from companion.measurement import MeasurementConfig
from companion.mission import MissionConfig
from companion.prediction import PredictionConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


@dataclass(frozen=True)
class CompanionConfig:
    """Everything the core needs; `config/default.yaml` and `config/paper.yaml` set it."""

    platform_size_m: float = 1.0
    camera: CameraModel = field(default_factory=CameraModel)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    height: HeightConfig = field(default_factory=HeightConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    cycles: CycleConfig = field(default_factory=CycleConfig)


def config_from_dict(data: dict, where: str = "config") -> CompanionConfig:
    return build(CompanionConfig, data, where)


def load_config(name_or_path: str) -> CompanionConfig:
    """A configuration by YAML path, or by name of a file in config/ (default, paper)."""
    path = Path(name_or_path)
    if not path.exists():
        path = CONFIG_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
        raise ConfigError(f"config {name_or_path!r}: no such file (known: {', '.join(known)})")
    return config_from_dict(read_yaml(path), str(path))

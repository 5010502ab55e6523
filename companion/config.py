"""The companion's configuration: the core's (`companion.core.config`) plus the flight service's, from YAML.

`config/default.yaml` is the project's best, `config/paper.yaml` reproduces
the paper as written. The shell loads one of them once (`load_config`) and
hands the typed object to the core, which never reads files.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from companion.config_loader import ConfigError, build, find_yaml, read_yaml
from companion.core.config import CoreConfig
from companion.service_config import ServiceConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


@dataclass(frozen=True)
class CompanionConfig(CoreConfig):
    """The core's settings and the service's (`service:`: link, camera, safety, logs)."""

    service: ServiceConfig = field(default_factory=ServiceConfig)


def config_from_dict(data: dict, where: str = "config") -> CompanionConfig:
    return build(CompanionConfig, data, where)


def load_config(name_or_path: str) -> CompanionConfig:
    """A configuration by YAML path, or by name of a file in config/ (default, paper, sim).

    A file may start from another with `extends: NAME_OR_PATH`: its keys then override the other's,
    section by section. `camera.calibration: FILE` (what `companion calibrate` writes; relative to the
    loaded YAML's folder) replaces the camera's size, field of view, K and distortion with the file's."""
    path = _find(name_or_path)
    data = _read_with_bases(path, ())
    calibration = _pop_calibration(data, path)
    config = config_from_dict(data, str(path))
    if calibration is None:
        return config
    from companion.calibration import load_calibration
    return replace(config, camera=load_calibration(calibration, config.camera))


def _pop_calibration(data: dict, path: Path) -> Path | None:
    camera = data.get("camera")
    if not isinstance(camera, dict) or "calibration" not in camera:
        return None
    camera = dict(camera)
    value = camera.pop("calibration")
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{path}.camera.calibration: {value!r} is not a file name")
    given = sorted({"K", "dist"} & camera.keys())
    if given:
        raise ConfigError(f"{path}.camera: calibration and {', '.join(given)} both given; the calibration file "
                          "holds them")
    data["camera"] = camera
    file = Path(value).expanduser()
    return file if file.is_absolute() else path.parent / file


def _find(name_or_path: str) -> Path:
    return find_yaml(name_or_path, CONFIG_DIR, "config")


def _read_with_bases(path: Path, seen: tuple[Path, ...]) -> dict:
    if path.resolve() in seen:
        raise ConfigError(f"{path}: extends itself (through {' -> '.join(str(p) for p in seen)})")
    data = read_yaml(path)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}.extends: {base!r} is not a config name or path")
    return _merge(_read_with_bases(_find(base), (*seen, path.resolve())), data)


def _merge(base: dict, over: dict) -> dict:
    merged = dict(base)
    for key, value in over.items():
        merged[key] = _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) \
            else value
    return merged

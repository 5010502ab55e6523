"""Height of the UAV above the deck top, the Z of eq. 3.

The downward rangefinder measures to the deck when its beam is on it and to
the ground otherwise, so its reading jumps by the deck's height at the edge.
The local altitude above home (home is where the vehicle armed: on the deck)
tells which surface the beam hit: the reading is the deck if it agrees with
that altitude, the ground if it agrees with that altitude plus the deck's
height. The EKF's altitude drifts by centimetres, not by half a metre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

SOURCES = ("rangefinder", "fused")


@dataclass(frozen=True)
class HeightConfig:
    # "rangefinder": the raw reading, as the paper's AR.Drone reported its
    # altitude; "fused": tilt-corrected, edge-aware, falling back to the
    # altitude above home when the rangefinder is out of range.
    source: str = "fused"
    platform_height_m: float = 0.5       # deck top above the ground
    rangefinder_max_age_s: float = 0.3   # an older reading is not used

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source: {self.source!r} is not one of {', '.join(SOURCES)}")


@dataclass(frozen=True)
class HeightEstimate:
    height_m: float            # vertical distance from the body origin down to the deck top
    source: str                # "deck", "ground", "altitude"
    by_altitude: bool = False  # deck or ground told apart by the altitude above home (fused), not assumed


def height_above_deck(config: HeightConfig, range_m: float | None, range_age_s: float,
                      roll: float, pitch: float, alt_above_home_m: float | None,
                      range_min_m: float = 0.0) -> HeightEstimate | None:
    """range_min_m: the sensor's minimum; a reading at it means "this close or closer", which is the deck
    whenever the altitude above home allows it (it reads the ground only from the deck's height up)."""
    fresh = range_m is not None and range_age_s <= config.rangefinder_max_age_s
    if config.source == "rangefinder":
        return HeightEstimate(range_m, "deck") if fresh else None
    if fresh:
        vertical = range_m * math.cos(roll) * math.cos(pitch)
        if alt_above_home_m is None:
            return HeightEstimate(vertical, "deck")
        if range_m <= range_min_m + 1e-6 and alt_above_home_m > range_min_m - config.platform_height_m:
            return HeightEstimate(min(vertical, max(alt_above_home_m, 0.0)), "deck", by_altitude=True)
        to_deck = abs(vertical - alt_above_home_m)
        to_ground = abs(vertical - config.platform_height_m - alt_above_home_m)
        if to_ground < to_deck:
            return HeightEstimate(vertical - config.platform_height_m, "ground", by_altitude=True)
        return HeightEstimate(vertical, "deck", by_altitude=True)
    if alt_above_home_m is not None:
        return HeightEstimate(alt_above_home_m, "altitude")
    return None

"""What the core asks of the autopilot: typed requests, carried out by the link or the lockstep harness.

The modes are ArduCopter's, by name; the link turns a name into its custom_mode number.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class SetMode:
    kind: ClassVar[str] = "set_mode"
    mode: str                                  # an ArduCopter mode name: GUIDED, BRAKE, LOITER, LAND

    def __str__(self) -> str:
        return f"set_mode={self.mode}"


@dataclass(frozen=True)
class Arm:
    kind: ClassVar[str] = "arm"

    def __str__(self) -> str:
        return "arm"


@dataclass(frozen=True)
class Disarm:
    kind: ClassVar[str] = "disarm"

    def __str__(self) -> str:
        return "disarm"


@dataclass(frozen=True)
class Takeoff:
    kind: ClassVar[str] = "takeoff"
    altitude_m: float                          # above home (the deck)

    def __str__(self) -> str:
        return f"takeoff={self.altitude_m:g}"


AutopilotRequest = SetMode | Arm | Disarm | Takeoff

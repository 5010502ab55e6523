"""Which autopilot the simulator plays: ArduCopter (sim/autopilot.py) or PX4 (sim/px4_autopilot.py)."""
from __future__ import annotations

from sitl_mock.sim.autopilot import Autopilot, AutopilotConfig
from sitl_mock.sim.px4_autopilot import Px4Autopilot
from sitl_mock.sim.world import World

PERSONALITIES = ("ardupilot", "px4")


def make_autopilot(personality: str, world: World, ardupilot: AutopilotConfig | None = None) -> Autopilot:
    """The autopilot model over world; `ardupilot` is the scenario's ArduCopter settings (PX4 runs at its
    defaults, as the real SITL reported them)."""
    if personality == "ardupilot":
        return Autopilot(world, ardupilot)
    if personality == "px4":
        return Px4Autopilot(world)
    raise ValueError(f"autopilot: {personality!r} is not one of {', '.join(PERSONALITIES)}")

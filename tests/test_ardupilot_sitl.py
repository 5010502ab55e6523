"""The companion on ArduPilot's own ArduCopter SITL: its ship is the moving deck (0.5 m/s, 12 m circle).

Skipped unless ARDUPILOT_SITL names an arducopter binary (config/ardupilot/README.md says how to build one).
"""
from __future__ import annotations

from sitl_mock.lab.ardupilot_demo import run_ardupilot_demo


def test_a_full_cycle_on_the_real_arducopter_lands_disarms_on_the_deck_and_rides_with_it(arducopter_sitl):
    binary, _ = arducopter_sitl
    lines = []
    ok, summary = run_ardupilot_demo(binary, cycles=1, ship_speed_mps=0.5, echo=lines.append)
    assert ok, summary + "\n" + "\n".join(lines[-40:])

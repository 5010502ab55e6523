"""The pipeline's wiring beyond detection and the mission: what it feeds the deck's estimate on the deck."""
from __future__ import annotations

import dataclasses

import pytest

from companion.config import load_config
from companion.core.mission import LANDED_IN_AIR, LANDED_ON_GROUND, MODE_GUIDED, State
from companion.core.pipeline import Observation, Pipeline, Telemetry

DT = 1.0 / 60.0


def ride(config, seconds: float, v_north: float = 4.0):
    """A UAV landed on a deck driving north: telemetry only, the camera sees no deck (it fills the view)."""
    pipeline = Pipeline(config, State.LANDED)
    command = None
    for k in range(int(round(seconds / DT))):
        t = k * DT
        tel = Telemetry(p_local=(v_north * t, 0.0, -0.5), v_local=(v_north, 0.0, 0.0), range_m=0.0, range_age_s=0.0,
                        alt_above_home_m=0.0, landed_state=LANDED_ON_GROUND)
        command = pipeline.step(Observation(t, tel))
    return command


def test_on_the_deck_the_estimate_follows_the_uav_which_the_deck_carries():
    command = ride(load_config("default"), 2.0)
    assert command.estimate is not None
    assert command.estimate.v_world[0] == pytest.approx(4.0, abs=0.05)
    assert command.estimate.p_world[0] == pytest.approx(4.0 * (2.0 - DT), abs=0.05)


def test_the_paper_runs_its_filter_on_detections_only():
    config = load_config("paper")
    assert not config.prediction.ride_deck
    assert ride(config, 2.0).estimate is None


def test_from_the_contact_the_estimate_follows_the_uav_on_a_turning_deck_not_a_straight_extrapolation():
    # LANDING, in contact (the autopilot's ON_GROUND comes 2-7 s later on ArduCopter): a deck on a 1.5 m/s,
    # 0.15 rad/s circle carries the UAV. Extrapolated on a straight line for 3 s the estimate would be a metre
    # off the deck when the takeoff needs it; riding from the contact it stays on the UAV, hence on the deck.
    import math

    v, w, radius = 1.5, 0.15, 10.0
    pipeline = Pipeline(load_config("default"), State.LANDING)
    pipeline.predictor.update(0.0, (radius, 0.0))
    pipeline.predictor.kf.x[2:4] = (0.0, v)                  # the deck's estimate at the last sighting
    pipeline.mission.m.last_seen_t = 0.0
    pipeline.mission.m.contact_t = DT
    command = None
    for k in range(1, int(round(3.0 / DT))):
        t = k * DT
        a = w * t
        tel = Telemetry(p_local=(radius * math.cos(a), radius * math.sin(a), -0.5),
                        v_local=(-v * math.sin(a), v * math.cos(a), 0.0), range_m=0.0, range_age_s=0.0,
                        alt_above_home_m=0.0, armed=True, mode=MODE_GUIDED,
                        landed_state=LANDED_IN_AIR)                     # not yet ON_GROUND
        command = pipeline.step(Observation(t, tel))
        assert command.state == State.LANDING
    uav = (radius * math.cos(w * t), radius * math.sin(w * t))
    straight = (radius, v * t)
    assert math.dist(straight, uav) > 0.5                   # what the old straight extrapolation would be off by
    assert math.dist(command.estimate.p_world, uav) < 0.1

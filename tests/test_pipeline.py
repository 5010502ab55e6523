"""The pipeline's wiring beyond detection and the mission: what it feeds the deck's estimate on the deck."""
from __future__ import annotations

import dataclasses

import pytest

from companion.config import load_config
from companion.core.mission import LANDED_ON_GROUND, State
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

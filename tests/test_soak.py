"""The lockstep soak: interrupted, it goes on from its checkpoint and comes out as the flight flown in one go."""
from __future__ import annotations

import json

import pytest

from sitl_mock.lab.soak import SoakSettings, report, run_soak

ONE_CYCLE = SoakSettings(cycles=1, seed=1, checkpoint_s=10.0)


def test_an_interrupted_soak_resumes_from_its_checkpoint_and_ends_as_the_uninterrupted_one(tmp_path):
    whole = run_soak(tmp_path / "whole", ONE_CYCLE)
    assert whole.finished
    interrupted = run_soak(tmp_path / "cut", ONE_CYCLE, stop_after_checkpoints=1)
    assert not interrupted.finished and 10.0 <= interrupted.world.t < 11.0
    resumed = run_soak(tmp_path / "cut", ONE_CYCLE)                       # a new process would do the same
    assert resumed.finished and resumed.world.t == whole.world.t
    assert resumed.judge.results == whole.judge.results
    assert [a.success for a in whole.judge.results] == [True]             # and it landed on the deck
    samples = [json.loads(line) for line in (tmp_path / "cut" / "samples.jsonl").read_text().splitlines()]
    assert [s["process"] for s in samples][:2] == [0, 1] and all(s["rss_mb"] > 0 for s in samples)
    assert "1 attempts, 1 landed on the deck, 0 touchdowns beside it" in report(tmp_path / "cut", resumed)


def test_a_soak_folder_is_not_resumed_with_other_settings(tmp_path):
    run_soak(tmp_path, ONE_CYCLE, stop_after_checkpoints=1)
    with pytest.raises(SystemExit, match="other settings"):
        run_soak(tmp_path, SoakSettings(cycles=2, seed=1, checkpoint_s=10.0))


def test_the_soak_s_pack_lasts_a_thousand_cycles_and_nothing_else_changes():
    # The simulator's 5000 mAh pack lasted 58 cycles (80 % of it, to the companion's 20 % reserve, which then
    # held every takeoff): about 69 mAh a cycle, so 1000 cycles need 69 Ah, within 80 % of the soak's pack.
    import dataclasses

    from sitl_mock.lab.scenarios import campaign_base
    from sitl_mock.lab.soak import SOAK_BATTERY_MAH, soak_scenario

    base = campaign_base(None)
    soak = soak_scenario(base)
    assert soak.world.sensors.battery_capacity_mah == SOAK_BATTERY_MAH
    assert 1000 * 0.8 * base.world.sensors.battery_capacity_mah / 58 < 0.8 * SOAK_BATTERY_MAH
    same_pack = dataclasses.replace(soak.world.sensors, battery_capacity_mah=base.world.sensors.battery_capacity_mah)
    assert dataclasses.replace(soak, world=dataclasses.replace(soak.world, sensors=same_pack)) == base

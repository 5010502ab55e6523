"""The soak over the wire: a leg is a companion process flying the mock; a run goes on with the cycles no
finished leg has flown, and its samples carry the companion's memory and task count."""
from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from sitl_mock.lab.soak_wire import Leg, WireSoakSettings, load_legs, load_samples, report, run_wire_soak

SETTINGS = WireSoakSettings(cycles=2, speedup=4.0, sample_s=1.0)


def test_a_resumed_soak_flies_the_missing_cycle_as_a_new_leg_and_samples_the_companion(tmp_path):
    (tmp_path / "settings.json").write_text(json.dumps(asdict(SETTINGS)))
    # Leg 0 finished one of the two cycles; leg 1 was interrupted (only its samples are there).
    (tmp_path / "legs.jsonl").write_text(json.dumps(asdict(Leg(0, 1, 1, 0, 0, 30.0, 10.0))) + "\n")
    (tmp_path / "samples.jsonl").write_text(json.dumps(
        {"leg": 1, "wall_s": 1.0, "sim_t": 4.0, "rss_mb": 100.0, "tasks": None, "log_mb": 0.0}) + "\n")
    legs = run_wire_soak(tmp_path, SETTINGS, echo=lambda text: None)
    assert [(x.leg, x.cycles) for x in legs] == [(0, 1), (2, 1)] and load_legs(tmp_path) == legs
    flown = legs[-1]
    assert flown.on_deck == 1 and flown.beside == 0 and flown.exit_code == 0     # landed on the deck
    mine = [x for x in load_samples(tmp_path) if x.leg == 2]
    assert mine and all(x.rss_mb > 20.0 for x in mine)                          # the companion's, not ours
    assert any(x.tasks is not None and x.tasks >= 2 for x in mine)               # its health line was read
    text = report(tmp_path, SETTINGS)
    assert "2 landings on the deck, 0 touchdowns not on it, 2 leg(s)" in text and "leg 1 (interrupted)" in text
    assert run_wire_soak(tmp_path, SETTINGS, echo=lambda text: None) == legs     # nothing left to fly


def test_a_soak_folder_is_not_resumed_with_other_settings(tmp_path):
    (tmp_path / "settings.json").write_text(json.dumps(asdict(SETTINGS)))
    with pytest.raises(SystemExit, match="other settings"):
        run_wire_soak(tmp_path, WireSoakSettings(cycles=3), echo=lambda text: None)

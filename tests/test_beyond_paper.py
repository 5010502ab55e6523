"""The beyond-the-paper benchmark's bookkeeping (sitl_mock.lab.beyond_paper): rows, pooled figures, targets."""
from __future__ import annotations

import json

import pytest

from sitl_mock.lab import beyond_paper
from sitl_mock.lab.beyond_paper import ROWS, Target, plan, read_records, row_figures, target_met


def record(seed: int, outcomes: list[tuple[bool, str | None, float | None]], planned: int | None = None,
           n: int = 100, sum_x: float = 5.0, sum_y: float = 3.0) -> dict:
    stats = {"n": n, "sum_abs_x": sum_x, "sum_abs_y": sum_y, "max_abs_x": 0.3, "max_abs_y": 0.2}
    return {"row": "r", "key": f"k{seed}", "seed": seed, "planned_attempts": planned or len(outcomes),
            "attempts": [{"success": s, "surface": surface, "touchdown_error_m": e} for s, surface, e in outcomes],
            "tracking": stats, "takeoff": stats, "relocalizations": 1, "sim_time_s": 10.0, "wall_time_s": 5.0}


def test_the_plan_flies_every_row_over_the_seeds_with_the_settings_it_names():
    rows = plan(seeds=3, per_flight=5, first_seed=4, only=None, log_dir=None)
    assert len(rows) == len(ROWS)
    for row, jobs in rows:
        assert [j.seed for j in jobs] == [4, 5, 6] and all(j.cycles.attempts == 5 for j in jobs)
        assert all(j.config.control.v_max_mps > 2.0 for j in jobs)         # ArduCopter's limits, every row
        assert {j.scenario.world.ugv.trajectory for j in jobs} == {row.settings["path"]}
    circle_4 = rows[-1][1][0].scenario.world.ugv
    assert circle_4.slip_factor * circle_4.v_mps / circle_4.w_radps == pytest.approx(100.0)   # the 100 m circle


def test_attempts_a_flight_never_got_to_count_as_failed():
    f = row_figures([record(1, [(True, "deck", 0.1), (False, "ground", None)]),
                     record(2, [], planned=3)])
    assert (f["attempts"], f["landed"], f["never_started"], f["off_deck"], f["ground"]) == (5, 1, 3, 1, 1)


def test_the_mae_is_pooled_over_the_frames_of_every_flight():
    f = row_figures([record(1, [(True, "deck", 0.1)], n=100, sum_x=10.0),
                     record(2, [(True, "deck", 0.3)], n=300, sum_x=10.0)])
    assert f["tracking"]["mae_x"] == pytest.approx(20.0 / 400)
    assert (f["touchdown_mean_m"], f["touchdown_max_m"]) == (pytest.approx(0.2), 0.3)


def test_a_target_is_judged_on_fifty_attempts_and_failed_as_soon_as_it_cannot_be_met():
    target = Target(49)
    ten_landed = row_figures([record(1, [(True, "deck", 0.1)] * 10)])
    assert target_met(target, ten_landed).startswith("not yet (10 of 50")
    two_failed = row_figures([record(1, [(True, "deck", 0.1)] * 8 + [(False, None, None)] * 2)])
    assert target_met(target, two_failed) == "**no** (after 10)"
    off_deck = row_figures([record(1, [(False, "ground", None)])])
    assert target_met(Target(45, off_deck_max=None), off_deck).startswith("not yet")   # as the 4 m/s rows
    assert target_met(target, off_deck).startswith("**no**")
    all_landed = row_figures([record(s, [(True, "deck", 0.1)] * 10) for s in range(5)])
    assert target_met(target, all_landed) == "yes"
    assert target_met(Target(50, mae_max_m=0.04), all_landed) == "**no**"   # MAE 0.05 m


def test_a_damaged_raw_file_is_named_with_its_line(tmp_path):
    raw = tmp_path / "raw.jsonl"
    raw.write_text(json.dumps(record(1, [])) + "\n{not json\n")
    with pytest.raises(ValueError, match="raw.jsonl:2"):
        read_records(raw)


def test_the_page_is_written_from_the_raw_file_alone(tmp_path):
    raw, out = tmp_path / "raw.jsonl", tmp_path / "page.md"
    rec = record(1, [(True, "deck", 0.12)] * 10) | {"row": ROWS[0].name, "command": "cmd", "commit": "abc"}
    raw.write_text(json.dumps(rec) + "\n")
    assert beyond_paper.main(["--report-only", "--raw", str(raw), "--out", str(out)]) == 0
    page = out.read_text()
    assert f"| {ROWS[0].name} | 10/10 |" in page and "not yet (10 of 50" in page and "`abc`" in page

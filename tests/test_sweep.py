"""Monte-Carlo sweeps (sitl_mock.lab.sweep): the sweep file, seeded attempts, Ray and pool runs, resuming, the report.

The flights are a two-attempt sweep of short cycles (land 6 s after takeoff) in mild conditions, flown once
by a process pool and once by Ray (skipped without ray); both must give the same rows but for the wall time.
"""
from __future__ import annotations

import csv

import pytest

from sitl_mock import cli
from sitl_mock.lab import sweep as sw
from sitl_mock.lab.harness import AttemptResult
from sitl_mock.lab.sweep_report import (bin_edges, bin_index, comparison_lines, mcnemar_exact_p, success_table,
                                        wilson_interval, write_report)
from sitl_mock.lab.sweep_store import COLUMN_NAMES, WALL_TIME_COLUMNS, ResultStore, pyarrow_available, read_rows

# The paper's abort threshold (section 3.1), as tests/test_harness.py uses it: a touchdown further off
# than 0.25 m is one the approach should never have finished.
TOUCHDOWN_ERROR_MAX_M = 0.25
SMALL = {
    "attempts": 2, "seed": 7,
    "cycle": {"land_after_s": 6.0},
    "max_sim_s": 40.0,
    "conditions": {
        "config": "default",
        "path": {"choice": ["linear", "circular"]},
        "v_mps": {"uniform": [0.3, 0.6]},
        "camera_latency_s": {"uniform": [0.03, 0.05]},
        "link_latency_s": 0.02,
    },
}


def _write_sweep(path, data=SMALL):
    import yaml

    path.write_text(yaml.safe_dump(data))
    return str(path)


# -- the sweep file ---------------------------------------------------------------------------------
@pytest.mark.parametrize("data, message", [
    ({**SMALL, "attempt": 3}, "unknown key 'attempt'"),
    ({**SMALL, "conditions": {"speed": 1.0}}, "conditions.speed: unknown condition"),
    ({**SMALL, "conditions": {"v_mps": {"gauss": [1, 2]}}}, "conditions.v_mps: expected a value"),
    ({**SMALL, "conditions": {"path": {"choice": ["zigzag"]}}}, "path 'zigzag' is not one of"),
    ({**SMALL, "conditions": {"path": {"uniform": [0, 1]}}}, "uniform needs numbers"),
    ({**SMALL, "conditions": {"v_mps": {"uniform": [0.0, 1.0]}}}, "must be above 0"),
    ({**SMALL, "conditions": {"wind_speed_mps": {"uniform": [2.0, 1.0]}}}, "low <= high"),
    ({**SMALL, "conditions": {"config": "nonesuch"}}, "config 'nonesuch': no such file"),
    ({**SMALL, "cycle": {"attempts": 3}}, "cycle.attempts: every sweep attempt is one cycle"),
    ({**SMALL, "cycle": {"land_after_z": 3}}, "cycle.land_after_z: unknown key"),
    ({**SMALL, "attempts": 0}, "attempts: expected a whole number >= 1"),
])
def test_sweep_file_refuses_what_it_cannot_use(tmp_path, data, message):
    path = _write_sweep(tmp_path / "bad.yaml", data)
    with pytest.raises(sw.SweepError, match=message) as info:
        sw.load_sweep(path)
    assert str(tmp_path / "bad.yaml") in str(info.value)


def test_the_example_sweep_loads_and_covers_all_paths():
    spec = sw.load_sweep("beyond_paper")
    assert spec.attempts >= 2000
    assert set(spec.distribution("path").values) == {"linear", "circular", "square", "back_and_forth", "random"}
    assert spec.distribution("v_mps").values[1] == 1.5
    assert spec.distribution("wind_speed_mps").kind == "uniform"


def test_an_unknown_sweep_name_lists_the_known_ones():
    with pytest.raises(sw.SweepError, match="known sweeps: .*beyond_paper"):
        sw.load_sweep("nonesuch")


# -- seeding -----------------------------------------------------------------------------------------
def test_conditions_depend_on_the_seed_and_attempt_alone(tmp_path):
    spec = sw.load_sweep(_write_sweep(tmp_path / "s.yaml"))
    first = [sw.draw_conditions(spec, a) for a in (1, 2, 3)]
    assert [sw.draw_conditions(spec, a) for a in (3, 2, 1)] == first[::-1]
    assert first[0] != first[1]
    assert all(0.3 <= c["v_mps"] <= 0.6 and c["path"] in ("linear", "circular") for c in first)
    assert all(c["link_latency_s"] == 0.02 and c["wind_speed_mps"] == 0.0 for c in first)
    # Another condition's distribution changed: this one's draws stay as they were (a stream each).
    other = dict(SMALL, conditions={**SMALL["conditions"], "camera_latency_s": 0.08})
    changed = sw.load_sweep(_write_sweep(tmp_path / "t.yaml", other))
    assert [sw.draw_conditions(changed, a)["v_mps"] for a in (1, 2, 3)] == [c["v_mps"] for c in first]
    assert changed.sweep_id != spec.sweep_id
    assert sw.attempt_seed(changed, 1) == sw.attempt_seed(spec, 1) != sw.attempt_seed(spec, 2)


def test_scenario_for_applies_wind_from_its_direction():
    base = sw.load_scenario(None)
    values = sw.draw_conditions(sw.sweep_from_dict({"attempts": 1}), 1)
    scenario = sw.scenario_for(base, {**values, "wind_speed_mps": 2.0, "wind_from_deg": 90.0,
                                      "sensor_noise_scale": 2.0})
    assert scenario.world.wind.east_mps == pytest.approx(-2.0)        # from the east: blows west
    assert scenario.world.wind.north_mps == pytest.approx(0.0, abs=1e-12)
    assert scenario.world.sensors.ekf_pos_noise_m == pytest.approx(2 * base.world.sensors.ekf_pos_noise_m)


# -- statistics ----------------------------------------------------------------------------------------
def test_wilson_interval_matches_published_values():
    # Newcombe (1998), Table I: 0/10 -> 0 to 0.2775, 10/10 -> 0.7225 to 1; 5/10 -> 0.2366 to 0.7634.
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    lo, hi = wilson_interval(1900, 2000)
    assert lo < 0.95 < hi and hi - lo < 0.02
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bins_are_equal_width_with_the_last_one_closed():
    edges = bin_edges([0.0, 0.5, 1.5])
    assert edges == pytest.approx([0.0, 0.5, 1.0, 1.5])
    assert [bin_index(v, edges) for v in (0.0, 0.49, 0.5, 1.2, 1.5)] == [0, 0, 1, 2, 2]
    rows = [{"path": p, "outcome": o} for p, o in (("a", "landed"), ("a", "off_deck"), ("b", "landed"))]
    table = success_table(rows, [lambda r: r["path"]])
    assert [(label, k, n) for label, k, n, _ in table] == [(("a",), 1, 2), (("b",), 1, 1)]


# -- flights -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    return sw.load_sweep(_write_sweep(folder / "small.yaml")), folder


@pytest.fixture(scope="module")
def pool_rows(small_sweep):
    spec, folder = small_sweep
    store = ResultStore(folder / "pool.csv", spec.sweep_id)
    assert sw.run_sweep(spec, store, "pool", jobs=2) == 2
    return read_rows(folder / "pool.csv")


def _without_wall_time(rows):
    return sorted(({k: v for k, v in r.items() if k not in WALL_TIME_COLUMNS} for r in rows),
                  key=lambda r: r["attempt"])


def test_a_small_sweep_lands_every_attempt(pool_rows):
    assert [r["attempt"] for r in sorted(pool_rows, key=lambda r: r["attempt"])] == [1, 2]
    for r in pool_rows:
        assert r["outcome"] == "landed", r
        assert r["touchdown_error_m"] < TOUCHDOWN_ERROR_MAX_M
        assert 0.0 < r["mae_x_m"] < 0.5 and 0.0 < r["mae_y_m"] < 0.5
        assert r["relocalizations"] == 0 and r["sim_time_s"] > 10.0 and r["wall_time_s"] > 0.0


def test_resume_skips_attempts_already_in_the_file(small_sweep, pool_rows, tmp_path):
    spec, folder = small_sweep
    path = tmp_path / "partial.csv"
    with open(folder / "pool.csv") as f:
        lines = f.readlines()
    kept = [line for line in lines[1:] if next(csv.reader([line]))[COLUMN_NAMES.index("attempt")] == "1"]
    path.write_text(lines[0] + kept[0] + "torn,last,li")            # attempt 1 done, a torn line after it
    store = ResultStore(path, spec.sweep_id)
    assert store.attempts() == {1}
    # Only attempt 2 is flown, alone in this process (as `sweep replay` flies it): the same row as the pool's.
    assert sw.run_sweep(spec, store, "pool", jobs=1) == 1
    assert _without_wall_time(read_rows(path)) == _without_wall_time(pool_rows)
    assert sw.run_sweep(spec, ResultStore(path, spec.sweep_id), "pool", jobs=1) == 0


def test_a_results_file_of_another_sweep_is_refused(small_sweep, pool_rows, tmp_path):
    spec, folder = small_sweep
    other = sw.sweep_from_dict({**SMALL, "seed": 8})
    with pytest.raises(sw.SweepError, match="holds rows of another sweep"):
        ResultStore(folder / "pool.csv", other.sweep_id)


def test_ray_and_the_pool_give_the_same_rows(small_sweep, pool_rows):
    pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[scale]')")
    if not pyarrow_available():
        pytest.skip("pyarrow is not installed (pip install -e '.[scale]')")
    spec, folder = small_sweep
    store = ResultStore(folder / "ray.parquet", spec.sweep_id)
    assert sw.run_sweep(spec, store, "ray") == 2
    assert _without_wall_time(read_rows(folder / "ray.parquet")) == _without_wall_time(pool_rows)


def test_the_report_names_rates_intervals_and_replay_commands(pool_rows, tmp_path):
    rows = [dict(r) for r in pool_rows]
    rows[0].update(outcome="off_deck", detail="touched down on the ground")
    files = write_report(rows, tmp_path / "report", "pool.csv", plots=False)
    text = (tmp_path / "report" / "README.md").read_text()
    assert files == [tmp_path / "report" / "README.md"]
    assert "Landed on the deck: **1/2 = 50.0 %**" in text
    lo, hi = wilson_interval(1, 2)
    assert f"{100 * lo:.1f} % - {100 * hi:.1f} %" in text
    first = rows[0]["attempt"]
    assert f"sitl-mock sweep replay {rows[0]['sweep_file']} --attempt {first} " in text
    assert text.index(f"| {first} | off_deck |") < text.index("| landed |", text.index("worst attempts"))


def test_the_report_draws_its_plots(pool_rows, tmp_path):
    pytest.importorskip("matplotlib", reason="matplotlib is not installed")
    files = write_report(pool_rows, tmp_path, "pool.csv")
    assert {p.name for p in files} >= {"README.md", "errors.png"}
    assert all(p.stat().st_size > 0 for p in files)


def test_the_command_line_refuses_a_bad_sweep_file(tmp_path, capsys):
    path = _write_sweep(tmp_path / "bad.yaml", {**SMALL, "colour": "red"})
    assert cli.main(["sweep", "run", path, "--jobs", "1"]) == 2
    assert "unknown key 'colour'" in capsys.readouterr().err


@pytest.mark.parametrize("fields, outcome, detail", [
    (dict(outcome="touchdown", success=True, surface="deck", touchdown_error_m=0.1), "landed", "landed (0.10 m)"),
    (dict(outcome="touchdown", success=False, surface="ground"), "off_deck", "touched down on the ground"),
    (dict(outcome="touchdown", success=False, surface="deck", crashed=True), "off_deck", "crashed"),
    (dict(outcome="touchdown", success=False, surface="deck"), "off_deck",
     "touchdown, but not on the deck when disarmed"),
    # The deck touched, then the landing abandoned: safe, not landed, and not off the deck.
    (dict(outcome="aborted", success=False, surface="deck"), "no_landing", "aborted after touching the deck"),
    (dict(outcome="relocalized", success=False, surface="ground"), "off_deck", "re-localized"),
    (dict(outcome=None, success=False, surface=None), "no_landing", "unfinished"),
])
def test_an_attempt_is_off_the_deck_only_if_it_touched_down_elsewhere(fields, outcome, detail):
    attempt = AttemptResult(**{**dict(index=1, start_t=10.0, end_t=20.0, touchdown_error_m=None), **fields})
    assert sw.attempt_outcome(attempt) == (outcome, detail)


def test_replay_flies_an_attempt_in_its_conditions_with_another_config(small_sweep, pool_rows, capsys):
    spec, folder = small_sweep
    sweep_file = folder / "small.yaml"
    first = min(pool_rows, key=lambda r: r["attempt"])
    # The paper's configuration in attempt 1's conditions: the same wind, path and seed, another controller.
    assert cli.main(["sweep", "replay", str(sweep_file), "--attempt", "1", "--config", "paper"]) == 0
    row = dict(line.split(": ", 1) for line in capsys.readouterr().out.splitlines())
    assert row["config"] == "paper" and row["seed"] == str(first["seed"]) and row["path"] == first["path"]
    assert float(row["mae_x_m"]) != pytest.approx(first["mae_x_m"], rel=1e-6)      # flown with another law
    assert cli.main(["sweep", "replay", str(sweep_file), "--attempt", "1", "--config", "no-such-config"]) == 2
    assert "--config" in capsys.readouterr().err


def test_the_exact_mcnemar_test_matches_the_binomial_tail():
    assert mcnemar_exact_p(0, 5) == pytest.approx(2 / 32)             # 5 discordant pairs, all one way
    assert mcnemar_exact_p(1, 9) == pytest.approx(2 * 11 / 1024)
    assert mcnemar_exact_p(4, 4) == 1.0 and mcnemar_exact_p(0, 0) == 1.0


def _paired(rows, config, outcomes):
    return [{**r, "config": config, "outcome": o, "detail": "landed (0.05 m)" if o == "landed" else "unfinished"}
            for r, o in zip(rows, outcomes)]


def test_compare_pairs_the_same_attempts_and_counts_who_landed_them(pool_rows, tmp_path, capsys):
    base = sorted(pool_rows, key=lambda r: r["attempt"])
    a, b = _paired(base, "default", ["landed", "landed"]), _paired(base, "paper", ["no_landing", "landed"])
    for name, rows in (("a.csv", a), ("b.csv", b)):
        store = ResultStore(tmp_path / name, rows[0]["sweep_id"])
        for row in rows:
            store.append(row)
    assert cli.main(["sweep", "compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]) == 0
    text = capsys.readouterr().out
    assert "| all | 2 | 2 | 1 | 1 | 0 | 1 |" in text                    # one discordant pair: p = 1
    assert "## Landed only with A (a.csv): 1" in text and "## Landed only with B (b.csv): 0" in text
    assert f"--attempt {base[0]['attempt']} " in text


def test_compare_refuses_attempts_flown_in_other_conditions(pool_rows):
    other = [{**r, "v_mps": r["v_mps"] + 0.1} for r in pool_rows]
    with pytest.raises(ValueError, match="v_mps differs"):
        comparison_lines(pool_rows, other, "a", "b")


def test_a_sweep_stopped_by_sigterm_keeps_every_row_it_flew(tmp_path):
    # The store writes every 5 s; killed by SIGTERM's default action (a cluster's scheduler, `kill`) the sweep
    # lost what came since. Two workers finish attempts 1 and 2 within 5 s of each other: the second one is
    # only in memory when the progress line for it appears.
    import signal
    import subprocess
    import sys

    path = _write_sweep(tmp_path / "four.yaml", {**SMALL, "attempts": 4})
    out = tmp_path / "rows.csv"
    run = subprocess.Popen([sys.executable, "-m", "sitl_mock.cli", "sweep", "run", path, "--out", str(out),
                            "--jobs", "2"], stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        for line in run.stderr:
            seen.append(line)
            if " 2/4 " in line:
                break
        run.send_signal(signal.SIGTERM)
        assert run.wait(timeout=60.0) == 128 + signal.SIGTERM, "".join(seen)
    finally:
        if run.poll() is None:
            run.kill()
    assert len(read_rows(out)) >= 2

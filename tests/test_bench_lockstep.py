"""The lockstep benchmark times the parts it names (its figures are printed, not asserted: see bench_lockstep)."""
from __future__ import annotations

import cv2
import pytest

from sitl_mock.lab.bench_lockstep import PARTS, bench_lockstep, report


def test_the_parts_are_timed_and_add_up_to_the_flights_cpu_time():
    threads = cv2.getNumThreads()
    bench = bench_lockstep(cycles=1, max_sim_s=4.0)           # the takeoff: frames rendered and searched
    assert cv2.getNumThreads() == threads                     # pinned to one thread for the run only
    r = bench.result
    assert r.sim_time_s == pytest.approx(4.0, abs=0.01) and r.frames >= 4.0 * 60 - 3
    for part in ("render", "detection", "core", "physics"):
        assert bench.part_s[part] > 0.0, part
    assert bench.part_s["harness"] >= 0.0
    assert sum(bench.part_s.values()) == pytest.approx(bench.cpu_s)
    lines = report(bench)
    assert len(lines) == len(PARTS) + 2 and all(part in "".join(lines) for part in PARTS)


def test_repeated_runs_report_the_fastest_and_the_spread(capsys, monkeypatch):
    from sitl_mock.lab import bench_lockstep as bench

    flown = []

    def short(cycles, seed, controller):
        flown.append((cycles, seed, controller))
        return bench_lockstep(cycles=1, max_sim_s=1.0)

    monkeypatch.setattr(bench, "bench_lockstep", short)
    assert bench.main(["--repeat", "2"]) == 0
    out = capsys.readouterr().out
    assert len(flown) == 2 and flown[0] == flown[1]
    assert "2 runs, fastest reported:" in out and "lockstep lifelong flight" in out
    factors = [float(x) for x in out.split("fastest reported: ")[1].split(" real time")[0].replace("x", "").split(", ")]
    assert factors == sorted(factors, reverse=True)


def test_repeat_below_1_is_refused():
    from sitl_mock.lab.bench_lockstep import main

    with pytest.raises(SystemExit):
        main(["--repeat", "0"])

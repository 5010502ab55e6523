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

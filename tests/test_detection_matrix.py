"""The detector, one factor at a time around a nominal frame (sitl_mock.lab.detection_matrix; the whole grid
is the bench's: `python -m sitl_mock.lab.detection_matrix --grid`). Seeded frames: each result is the same
every run, so the floors below are not bounds on noise."""
from __future__ import annotations

import pytest

from sitl_mock.lab.detection_matrix import ONE_AT_A_TIME, Cell, score

# Floors, with a margin below what was measured (the worst cell: 100 % detected, p95 1.1 px, 1.6 cm).
MIN_RATE = 0.95
MAX_P95_PX = 2.0
MAX_P95_M = 0.03


@pytest.mark.parametrize("cell", ONE_AT_A_TIME, ids=Cell.label)
def test_every_factor_keeps_the_deck_detected_and_its_centre_accurate(cell):
    s = score(cell, n=20)
    assert s.rate >= MIN_RATE, f"{cell.label()}: {s.detected}/{s.frames} detected"
    assert s.p95_px <= MAX_P95_PX and s.p95_m <= MAX_P95_M, (s.p95_px, s.p95_m)

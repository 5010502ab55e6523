"""The detector, one factor at a time around a nominal frame (sitl_mock.lab.detection_matrix; the whole grid
is the bench's: `python -m sitl_mock.lab.detection_matrix --grid`). Seeded frames: each result is the same
every run, so the floors below are not bounds on noise."""
from __future__ import annotations

import pytest

import dataclasses

from companion.core.config import CoreConfig
from companion.core.detection import PlatformDetector
from companion.core.pipeline import Pipeline
from sitl_mock.lab.detection_matrix import ONE_AT_A_TIME, Cell, camera_configs, score

# Floors, with a margin below what was measured (the worst cell: 100 % detected, p95 1.1 px, 1.6 cm).
MIN_RATE = 0.95
MAX_P95_PX = 2.0
MAX_P95_M = 0.03


@pytest.mark.parametrize("cell", ONE_AT_A_TIME, ids=Cell.label)
def test_every_factor_keeps_the_deck_detected_and_its_centre_accurate(cell):
    s = score(cell, n=20)
    assert s.rate >= MIN_RATE, f"{cell.label()}: {s.detected}/{s.frames} detected"
    assert s.p95_px <= MAX_P95_PX and s.p95_m <= MAX_P95_M, (s.p95_px, s.p95_m)


def test_the_pipeline_gives_its_detector_the_camera_s_calibration():
    # A barrel lens (k1 -0.2) at 0.8 m bows the deck's sides: fitted straight in the image, it is never found.
    cell = Cell(distorted=True, height_m=0.8, yaw_rel_deg=0.0)
    _, _, model = camera_configs(cell)
    assert score(cell, n=5, detector=PlatformDetector()).rate == 0.0
    pipeline = Pipeline(dataclasses.replace(CoreConfig(), camera=model))
    s = score(cell, n=5, detector=pipeline.colour)
    assert s.rate == 1.0 and s.p95_px <= MAX_P95_PX


def test_lockstep_flights_through_a_barrel_lens_land_every_time(tmp_path):
    # Three life-long cycles of the paper's circle with the renderer's barrel lens and the companion told its
    # calibration (seeded: the same every run). Before the detector fitted the deck's sides undistorted, the
    # second attempt re-localized (the deck lost below about 1.1 m); ten cycles: 9/10 then, 10/10 now.
    from sitl_mock.lab.campaign import CampaignSettings, campaign_jobs, run_job
    from sitl_mock.lab.detection_matrix import DISTORTION
    from sitl_mock.lab.scenarios import campaign_base

    config = tmp_path / "lens.yaml"
    config.write_text(f"extends: default\ncamera:\n  dist: {list(DISTORTION)}\n")
    base = campaign_base(None)
    base = dataclasses.replace(base, camera=dataclasses.replace(base.camera, distortion=DISTORTION))
    (job,) = campaign_jobs(CampaignSettings(scenario="lifelong", cycles=3, seed=1, controller=str(config)), base)
    result = run_job(job)
    assert [a.success for a in result.attempts] == [True] * 3, [a.outcome for a in result.attempts]
    assert max(result.touchdown_errors_m) < 0.15

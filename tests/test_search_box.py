"""The pipeline's search box (companion.core.pipeline): it grows after each miss, and a long loss must not
grow it past any number (doubling 1024 times overflows to inf, and inf - inf is nan)."""
from __future__ import annotations

import numpy as np

from companion.core.mission import State
from companion.core.pipeline import Observation, Pipeline, Telemetry
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformPose


def test_the_deck_is_found_again_after_a_loss_longer_than_the_box_can_double():
    camera = DownwardCamera(CameraConfig(), seed=3)
    body = np.array([-0.15, 0.0, -4.5])
    deck = camera.render(body, 0.0, 0.0, 0.0, PlatformPose(0.0, 0.0, 0.3))
    ground = camera.render(body, 0.0, 0.0, 0.0, PlatformPose(500.0, 500.0, 0.0))
    pipeline = Pipeline(state=State.TRACKING)
    tel = Telemetry(p_local=(0.0, 0.0, -4.5), v_local=(0.0, 0.0, 0.0), range_m=4.0, range_age_s=0.0,
                    alt_above_home_m=4.0, armed=True)
    assert pipeline.step(Observation(0.0, tel, deck)).detection is not None
    for i in range(1100):
        pipeline.step(Observation(0.01 * (i + 1), tel, ground))
    assert pipeline.step(Observation(12.0, tel, deck)).detection is not None

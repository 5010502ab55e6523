"""The camera's timing: capture at the camera rate, deliver latency_s later.

Pure (no sockets, no clocks): the real-time runner publishes what `step`
releases to its frame server, the lockstep harness hands it to the companion
core, so both see frames on the same schedule. A frame is rendered from the
ground truth at its capture time and carries that time; it becomes available
latency_s of simulated time later, as a real camera's frame reaches the
companion after exposure, transfer and decoding.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformConfig
from sitl_mock.sim.world import World

_TIME_EPS_S = 1e-9     # sim times are sums of float steps: 1/60 s must not slip by one step


@dataclass(frozen=True)
class CapturedFrame:
    seq: int               # capture counter, from 0
    t_capture_s: float     # sim time of the exposure (the truth pose it shows)
    frame: np.ndarray      # BGR8


class CameraFeed:
    """Renders the truth pose at the camera rate; `step` returns the frames due by now, oldest first."""

    def __init__(self, config: CameraConfig, platform: PlatformConfig, seed: int):
        self.camera = DownwardCamera(config, platform, seed)
        self.period_s = 1.0 / config.rate_hz
        self.latency_s = config.latency_s
        self.next_capture_s = 0.0
        self.seq = 0
        self._in_flight: deque[CapturedFrame] = deque()

    def step(self, world: World) -> list[CapturedFrame]:
        """Call once per physics step, after the world has advanced to world.t."""
        t = world.t
        if t + _TIME_EPS_S >= self.next_capture_s:
            s = world.truth
            frame = self.camera.render(s.p_world, s.roll, s.pitch, s.yaw, world.deck_pose())
            self._in_flight.append(CapturedFrame(self.seq, t, frame))
            self.seq += 1
            self.next_capture_s += self.period_s
            if self.next_capture_s <= t:               # never a burst of captures after a stall
                self.next_capture_s = t + self.period_s
        released = []
        while self._in_flight and self._in_flight[0].t_capture_s + self.latency_s <= t + _TIME_EPS_S:
            released.append(self._in_flight.popleft())
        return released

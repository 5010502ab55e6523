"""The real-time loop of the `sitl-mock` process.

Each iteration advances the autopilot and the world by one fixed physics step,
captures a camera frame when one is due, serves MAVLink, and then waits for the
wall clock to catch up with `speedup` x simulated time. The simulation never
races to catch up after a stall: it re-anchors its clock and says so once.
"""
from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections.abc import Callable

from companion import frame_protocol
from sitl_mock.wire.background import BackgroundLoop
from sitl_mock.sim.autopilot import Autopilot
from sitl_mock.sim.camera_feed import CameraFeed
from sitl_mock.sim.faults import CameraFaultModel, Faults, LinkFaultModel, SensorFaultModel
from sitl_mock.wire.frame_stream import FrameServer
from sitl_mock.sim.personality import make_autopilot
from sitl_mock.wire.mavlink_server import DEFAULT_ENDPOINTS, GeoOrigin, MavlinkServer
from sitl_mock.wire.px4_mavlink_server import PX4_ENDPOINTS, Px4MavlinkServer
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.world import World

log = logging.getLogger(__name__)

DEFAULT_PHYSICS_DT_S = 1.0 / 120.0
DEFAULT_FRAME_PORT = frame_protocol.DEFAULT_PORT
MAX_LAG_S = 0.25          # wall seconds behind schedule before the loop gives up catching up
_TIME_EPS_S = 1e-9


class FramePublisher:
    """The camera feed's released frames, served on the TCP frame stream."""

    def __init__(self, feed: CameraFeed, host: str, port: int, faults: CameraFaultModel | None = None):
        self.feed = feed
        self.server = FrameServer(host, port)
        self.faults = faults

    def step(self, world: World) -> None:
        for f in self.feed.step(world):
            image = f.frame if self.faults is None else self.faults.frame(f.t_capture_s, f.frame)
            if image is not None:
                self.server.publish(f.seq, f.t_capture_s, image)
        if self.faults is not None and self.faults.disconnect_due(world.t):
            self.server.drop_clients()
        self.server.poll()

    def close(self) -> None:
        self.server.close()


class Runner(BackgroundLoop):
    """One simulated flight: world, autopilot, MAVLink server and camera feed, paced against the wall clock.

    speedup: simulated seconds per wall second; 0 runs as fast as possible.
    frame_port: TCP port of the camera frame stream (0 picks a free one), None for no camera.
    observer: called after every physics step, in the loop's thread (ground-truth metrics).
    A Runner runs once: `run()` (blocking, stops on SIGINT/SIGTERM when in the main
    thread) or `start()` ... `stop()` (a background thread, for tests).
    """

    thread_name = "sitl-mock"

    def __init__(self, scenario: Scenario, speedup: float = 1.0,
                 endpoints: list[str] | tuple[str, ...] | None = None,
                 frame_port: int | None = DEFAULT_FRAME_PORT, physics_dt: float = DEFAULT_PHYSICS_DT_S,
                 frame_host: str = "127.0.0.1", origin: GeoOrigin = GeoOrigin(),
                 observer: Callable[[World, Autopilot], None] | None = None, signing_key: bytes | None = None,
                 autopilot: str = "ardupilot"):
        if not speedup >= 0.0:
            raise ValueError(f"speedup must be >= 0 (0 = as fast as possible), got {speedup}")
        if not physics_dt > 0.0:
            raise ValueError(f"physics_dt must be > 0, got {physics_dt}")
        self.speedup = speedup
        self.physics_dt = physics_dt
        self.observer = observer
        self.world = World(scenario.world, scenario.faults)
        self.autopilot = make_autopilot(autopilot, self.world, scenario.autopilot)
        faults, seed = scenario.faults, scenario.world.seed
        link_faults = LinkFaultModel(faults.link, seed) if faults.link.active else None
        # Each personality's ports by default: ArduPilot SITL's, or PX4's (UDP 14540 for the companion).
        if autopilot == "px4":
            self.server = Px4MavlinkServer(self.autopilot, endpoints or PX4_ENDPOINTS, origin, signing_key,
                                           link_faults)
        else:
            self.server = MavlinkServer(self.autopilot, endpoints or DEFAULT_ENDPOINTS, origin, signing_key,
                                        link_faults)
        try:
            self.camera = None if frame_port is None else FramePublisher(
                CameraFeed(scenario.camera, scenario.world.platform, seed), frame_host, frame_port,
                CameraFaultModel(faults.camera, seed) if faults.camera.active else None)
        except OSError:
            self.server.close()
            raise
        BackgroundLoop.__init__(self)
        self._warned_lag = False
        self._closed = False
        self._injections: queue.SimpleQueue[tuple[Faults, int]] = queue.SimpleQueue()

    def inject(self, faults: Faults, seed: int) -> None:
        """Inject faults at the next physics step, their windows counted from it (from any thread). They replace
        the faults given so far, the scenario's included."""
        self._injections.put((faults, seed))

    def _inject_now(self, faults: Faults, seed: int) -> None:
        t = self.world.t
        self.world.faults = SensorFaultModel(faults, seed, origin_s=t)
        if faults.link.active:
            self.server.inject_link_faults(LinkFaultModel(faults.link, seed, origin_s=t))
        if self.camera is not None and faults.camera.active:
            self.camera.faults = CameraFaultModel(faults.camera, seed, origin_s=t)

    @property
    def frame_address(self) -> tuple[str, int] | None:
        return None if self.camera is None else self.camera.server.address

    # -- running -------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Run until stopped or until the simulated clock reaches duration_s; then close everything."""
        restore = self._install_signal_handlers()
        try:
            self._loop(duration_s)
        finally:
            for sig, handler in restore.items():
                signal.signal(sig, handler)
            self.close()

    def _install_signal_handlers(self) -> dict:
        if threading.current_thread() is not threading.main_thread():
            return {}
        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: self._stop.set())
        return previous

    def _loop(self, duration_s: float | None) -> None:
        world, dt = self.world, self.physics_dt
        wall0, sim0 = time.monotonic(), world.t
        while not self._stop.is_set():
            if duration_s is not None and world.t + _TIME_EPS_S >= duration_s:
                return
            while not self._injections.empty():
                self._inject_now(*self._injections.get())
            self.autopilot.step(dt)
            if self.observer is not None:
                self.observer(world, self.autopilot)
            if self.camera is not None:
                self.camera.step(world)
            self.server.poll()
            self.server.update()
            if self.speedup > 0:
                wall0, sim0 = self._pace(wall0, sim0)

    def _pace(self, wall0: float, sim0: float) -> tuple[float, float]:
        """Sleep until the wall clock matches the sim clock; re-anchor (and warn once) if far behind."""
        ahead_s = wall0 + (self.world.t - sim0) / self.speedup - time.monotonic()
        if ahead_s > 0:
            time.sleep(ahead_s)
        elif -ahead_s > MAX_LAG_S:
            if not self._warned_lag:
                log.warning("cannot keep up with %gx real time; running as fast as it can", self.speedup)
                self._warned_lag = True
            return time.monotonic(), self.world.t
        return wall0, sim0

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.server.close()
        if self.camera is not None:
            self.camera.close()

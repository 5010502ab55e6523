"""A test rig for the flight service: the mock in a thread, the service in another, links that can fail.

The service (companion.app.Service) flies the mock over real TCP sockets: MAVLink through a relay that can
go silent (a radio dropout) and, when asked for, camera frames through a relay that can freeze (a stalled
camera). A ground
station's view of the mock comes from its second MAVLink port; signals go through companion.signal, as
`companion signal` sends them.

Signed (signing_key given): the mock signs and checks with that key and has three ports, as a signed
ArduPilot is set up: SERIAL0 (unsigned still accepted there, `serial0_url`), SERIAL1 for the companion
(through the relay) and SERIAL2 for the ground station (`gcs_url`), whose signals are signed with link id 2.
"""
from __future__ import annotations

import asyncio
import dataclasses
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from companion.app import Service
from companion.config import load_config
from companion.mavlink.connection import LinkError
from companion.mavlink.link import MavlinkLink
from companion.mavlink.signing import Signing, SigningSettings, load_key
from companion.signal import send_signal
from sitl_mock.wire.relay import Relay
from sitl_mock.wire.runner import Runner
from sitl_mock.sim.scenario import Scenario

SPEEDUP = 2.0
# Mock, service and relays share this process and its two cores with the test: the camera at 30 Hz
# instead of 60 halves the rendering and detection load. These tests judge the service's decisions;
# tracking accuracy is measured at 60 Hz by the campaigns, and the demo flies 60 Hz over two processes.
TEST_CAMERA_HZ = 30.0


class Rig:
    """The mock, relays for MAVLink and camera, and a Service on its own event loop in a thread."""

    def __init__(self, scenario: Scenario | None = None, config: str = "sim", speedup: float = SPEEDUP,
                 service_changes: dict | None = None, mission: str = "wait", cycles: int | None = None,
                 log_dir=None, frame_relay: bool = False, service: bool = True, signing_key: Path | None = None):
        scenario = scenario or Scenario()
        scenario = dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, rate_hz=TEST_CAMERA_HZ))
        self._tmp = tempfile.TemporaryDirectory(prefix="rig-logs-")
        key = load_key(signing_key) if signing_key is not None else None
        self.gcs_signing = Signing(key, link_id=2) if key is not None else None
        self.runner = Runner(scenario, speedup=speedup, endpoints=["tcpin:127.0.0.1:0"] * (3 if key else 2),
                             frame_port=0, signing_key=key)
        self.runner.start()
        ports = self.runner.server.tcp_ports
        self.serial0_url = f"tcp:127.0.0.1:{ports[0]}"
        self.mavlink = Relay(("127.0.0.1", ports[1 if key else 0]))
        self.frames = Relay(self.runner.frame_address) if frame_relay else None
        self.gcs_url = f"tcp:127.0.0.1:{ports[-1]}"
        service_changes = dict(service_changes or {})
        if key is not None:
            self.signing_state = Path(self._tmp.name) / "signing-state.json"
            service_changes["link"] = {**service_changes.get("link", {}), "signing": SigningSettings(
                str(signing_key), str(self.signing_state), link_id=1, persist_period_s=1.0)}
        c = load_config(config)
        for section, changes in service_changes.items():
            c = dataclasses.replace(c, service=dataclasses.replace(
                c.service, **{section: dataclasses.replace(getattr(c.service, section), **changes)}))
        self.config = c
        self.log_dir = log_dir or Path(self._tmp.name)
        self.mission, self.cycles = mission, cycles
        self.service: Service | None = None
        self.exit_code: int | None = None
        self._thread: threading.Thread | None = None
        if service:
            self.start_service()

    @property
    def world(self):
        return self.runner.world

    @property
    def autopilot(self):
        return self.runner.autopilot

    def start_service(self) -> None:
        self.service = Service(self.config, f"tcp:127.0.0.1:{self.mavlink.port}",
                               f"sim:127.0.0.1:{self.frames.port if self.frames else self.runner.frame_address[1]}",
                               self.mission, self.cycles,
                               self.log_dir, handle_signals=False)
        self.exit_code = None
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.exit_code = self._loop.run_until_complete(self.service.run())

    def stop_service(self, timeout_s: float = 10.0) -> None:
        """As SIGTERM does: the service stops commanding and leaves the vehicle in its hold mode."""
        self._loop.call_soon_threadsafe(self.service.stop, "test stop")
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), "the service did not stop"

    def start_process(self) -> subprocess.Popen:
        """`companion run` as its own process instead of the in-process service (stop that first)."""
        command = [sys.executable, "-m", "companion.cli", "run", "--connect", f"tcp:127.0.0.1:{self.mavlink.port}",
                   "--camera", f"sim:127.0.0.1:{self.runner.frame_address[1]}", "--config", "sim",
                   "--log-dir", str(self.log_dir)]
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def signal(self, name: str, timeout_s: float = 5.0, source: tuple[int, int] = (255, 190),
               signed: bool = True, url: str | None = None):
        return asyncio.run(send_signal(url or self.gcs_url, name, timeout_s=timeout_s, source=source,
                                       signing=self.gcs_signing if signed else None))

    def signal_quietly(self, name: str) -> str | None:
        """The answer's MAV_RESULT name, or None if nobody answered (yet)."""
        try:
            return self.signal(name, timeout_s=1.5).result
        except LinkError:
            return None

    def gcs(self, action):
        """action(link) on a ground station's link to the mock's second port (a pilot's commands)."""
        async def run():
            link = MavlinkLink(self.gcs_url, source_system=255, source_component=190, signing=self.gcs_signing)
            try:
                await link.connect(5.0)
                return await action(link)
            finally:
                link.close()
        return asyncio.run(run())

    def gcs_set_mode(self, mode: str):
        return self.gcs(lambda link: link.set_mode(mode))

    def wait_for(self, condition, sim_timeout_s: float, what: str) -> None:
        """Wait until condition() holds, at most sim_timeout_s of simulated time."""
        t_end = self.world.t + sim_timeout_s
        wall_end = time.monotonic() + 3 * sim_timeout_s / self.runner.speedup + 10.0
        while not condition():
            if self.world.t > t_end or time.monotonic() > wall_end:
                state = self.service.supervisor.pipeline.state.value if self.service is not None else "-"
                raise AssertionError(f"{what}: not within {sim_timeout_s:g} s of sim time "
                                     f"(state {state}, mode {self.autopilot.mode.name})")
            time.sleep(0.01)

    def wait_state(self, state: str, sim_timeout_s: float) -> None:
        self.wait_for(lambda: self.service.supervisor.pipeline.state.value == state, sim_timeout_s, f"state {state}")

    def close(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            try:
                self.stop_service()
            except AssertionError:
                pass
        self._tmp.cleanup()
        self.mavlink.close()
        if self.frames is not None:
            self.frames.close()
        self.runner.stop()

"""`sitl-mock demo` (`make demo`): the mock and the companion, two processes over MAVLink.

This process runs the mock (sped up) with the UGV driving the default circle
(0.5 m/s, 0.05 rad/s), then starts `companion run --mission cycles` as a
separate process, connected over TCP MAVLink and the camera frame stream,
exactly as it would fly a real autopilot. The companion flies the paper's
automated cycles (section 4.2.3): take off, track, land signal 10 s after
takeoff, touchdown, rest 1 s, again. The mock judges every landing by its
ground truth, as the campaigns do (`sitl_mock.lab.harness`): a landing is on the
platform when the drone's centre touched down inside the deck's footprint and
it was still on the deck when it disarmed. One summary line at the end; exit
status 0 only if the companion finished and every cycle landed on the platform.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sitl_mock.sim.autopilot import Autopilot
from sitl_mock.lab.harness import truth_sample
from sitl_mock.sim.tracking_error import ErrorStats
from sitl_mock.wire.runner import Runner
from sitl_mock.lab.scenarios import load_scenario
from sitl_mock.sim.world import World

DEFAULT_SPEEDUP = 2.0
DEFAULT_CYCLES = 3
_MISSION_LINE = re.compile(r"mission: (\d+) attempts, (\d+) touchdowns, (\d+) re-localizations")


@dataclass
class Truth:
    """Ground truth gathered after every physics step: tracking errors while airborne, disarms."""

    errors: ErrorStats = field(default_factory=ErrorStats)
    disarms: list[tuple[float, str | None]] = field(default_factory=list)    # (t, world.contact)
    _armed: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, world: World, autopilot: Autopilot) -> None:
        with self._lock:
            if world.contact is None:
                sample = truth_sample(world)
                self.errors.add(sample.error_x, sample.error_y)
            if self._armed and not autopilot.armed:
                self.disarms.append((world.t, world.contact))
            self._armed = autopilot.armed


@dataclass(frozen=True)
class Landing:
    t: float
    on_platform: bool
    error_m: float | None


def judge(world: World, truth: Truth) -> list[Landing]:
    """Every touchdown followed by a disarm, judged: on the platform, and still on it when disarmed."""
    landings = []
    for td in world.touchdowns:
        disarm = next(((t, contact) for t, contact in truth.disarms if t >= td.t), None)
        if disarm is None:
            continue
        later = [other for other in world.touchdowns if td.t < other.t <= disarm[0]]
        if later:
            continue                          # bounced: the last contact before the disarm counts
        ok = td.on_deck and not td.crashed and disarm[1] == "deck"
        landings.append(Landing(td.t, ok, math.hypot(*td.offset_deck_m) if td.on_deck else None))
    return landings


def companion_command(mavlink_port: int, frame_address: tuple[str, int], cycles: int, log_dir: Path,
                      config: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", "run", "--connect", f"tcp:127.0.0.1:{mavlink_port}",
            "--camera", f"sim:{frame_address[0]}:{frame_address[1]}", "--config", config,
            "--mission", "cycles", "--cycles", str(cycles), "--log-dir", str(log_dir)]


def run_demo(speedup: float = DEFAULT_SPEEDUP, cycles: int = DEFAULT_CYCLES, timeout_s: float = 240.0,
             config: str = "sim", scenario: str | None = None, log_dir: Path | None = None,
             echo=print, autopilot: str = "ardupilot") -> tuple[bool, str]:
    """Fly the demo; (all landed on the platform, the summary line)."""
    truth = Truth()
    runner = Runner(load_scenario(scenario), speedup=speedup,
                    endpoints=["tcpin:127.0.0.1:0", "udpout:127.0.0.1:14550"], frame_port=0, observer=truth,
                    autopilot=autopilot)
    port = runner.server.tcp_ports[0]
    echo(f"sitl-mock demo: mock ({autopilot}) at {speedup:g}x real time, MAVLink on tcp:127.0.0.1:{port} (a ground station "
         f"on udp 14550 can watch), camera on tcp:{runner.frame_address[0]}:{runner.frame_address[1]}")
    own_dir = tempfile.TemporaryDirectory(prefix="companion-demo-") if log_dir is None else None
    log_dir = Path(own_dir.name) if own_dir is not None else log_dir
    wall0 = time.monotonic()
    runner.start()
    command = companion_command(port, runner.frame_address, cycles, log_dir, config)
    echo("sitl-mock demo: starting " + " ".join(command[2:]))
    mission = companion = None
    try:
        companion = CompanionProcess(command, echo)
        code = companion.wait(timeout_s)
        mission = companion.mission
    finally:
        if companion is not None:
            companion.kill()           # stopped early (SIGTERM, ^C): not left flying on
        runner.stop()
        if own_dir is not None:
            own_dir.cleanup()
    landings = judge(runner.world, truth)
    on_platform = sum(1 for landing in landings if landing.on_platform)
    errors = [landing.error_m for landing in landings if landing.error_m is not None]
    reloc = mission.group(3) if mission else "?"
    e = truth.errors
    td = f"touchdown error mean {sum(errors) / len(errors):.3f} m max {max(errors):.3f} m" if errors else \
        "no touchdown on the platform"
    ok = code == 0 and on_platform == cycles and len(landings) == cycles
    summary = (f"demo {'OK' if ok else 'FAILED'}: {on_platform}/{cycles} landed on the platform, "
               f"{reloc} re-localizations, MAE x {e.mae_x:.3f} m y {e.mae_y:.3f} m, {td}; "
               f"{runner.world.t:.0f} s simulated in {time.monotonic() - wall0:.0f} s; companion exit {code}")
    return ok, summary


class CompanionProcess:
    """`companion run` as a process of its own: its output echoed indented, its mission line kept."""

    def __init__(self, command: list[str], echo):
        self.echo = echo
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self._relay = OutputRelay(self.proc, echo)

    @property
    def mission(self) -> re.Match | None:
        return self._relay.mission

    def wait(self, timeout_s: float) -> int:
        """Its exit status; SIGTERM (the vehicle left holding) if it has not finished within timeout_s."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            code = self.proc.wait(15)
            self.echo(f"sitl-mock demo: the companion did not finish within {timeout_s:g} s")
        self._relay.join(2.0)
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()


class OutputRelay(threading.Thread):
    """The companion's output, echoed indented; its mission line kept."""

    def __init__(self, proc: subprocess.Popen, echo):
        super().__init__(daemon=True)
        self.proc, self.echo = proc, echo
        self.mission: re.Match | None = None
        self.start()

    def run(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip()
            self.mission = _MISSION_LINE.search(line) or self.mission
            self.echo("  | " + line)


def main(speedup: float = DEFAULT_SPEEDUP, cycles: int = DEFAULT_CYCLES, config: str = "sim",
         autopilot: str = "ardupilot", log_dir: Path | None = None) -> int:
    ok, summary = run_demo(speedup, cycles, config=config, log_dir=log_dir, echo=lambda text: print(text, flush=True),
                           autopilot=autopilot)
    print(summary, flush=True)
    return 0 if ok else 1

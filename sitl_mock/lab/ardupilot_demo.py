"""`sitl-mock demo --ardupilot BINARY`: the companion flies N cycles on ArduPilot's own ArduCopter SITL.

The real autopilot replaces the mock: this starts the `arducopter` binary
with its ship simulation (the moving deck, `config/ardupilot/`), the
companion (`companion run --mission cycles`, a process of its own on the
SITL's first port, 5760) and `sitl_mock.wire.attach` (the camera world, on
5763), which renders the downward camera from the SITL's truth and judges
every touchdown. The summary line is the mock demo's: landings on the deck
(touchdown on it, disarmed, carried away by it), touchdown error, tracking
MAE (from the SITL's truth, while airborne).

The SITL is not part of the README's commands: a fresh machine has no
binary. Build one as ../shared/ARDUPILOT_SITL.md says; copter.parm (the
SITL's default parameters, from the ArduPilot tree) must lie next to the
binary, in ../run/ beside its folder, or in $ARDUPILOT_SITL_PARAMS.
"""
from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from sitl_mock.lab.demo import CompanionProcess
from sitl_mock.wire.attach import Attach
from sitl_mock.wire.relay import Relay

REPO = Path(__file__).resolve().parents[2]
PARAMS_DIR = REPO / "config" / "ardupilot"
SITL_PORTS = (5760, 5762, 5763)
SHIP_CIRCLE_M = 24.0       # SIM_SHIP_PSIZE in config/ardupilot/ship.parm: a 12 m radius
BOOT_S = 120.0             # EKF origin about 40 s after start, arming after it (config/ardupilot/README.md)
RIDE_JUDGED_S = 8.0
CYCLE_S = 45.0             # takeoff, 10 s of tracking, landing, rest: about 30 s; generous


class SitlError(RuntimeError):
    """The SITL cannot be started here (no binary, no copter.parm, ports taken)."""


def copter_parm(binary: Path) -> Path:
    """ArduPilot's default copter parameters for this binary: next to it, in ../run/, or $ARDUPILOT_SITL_PARAMS."""
    places = [Path(os.environ["ARDUPILOT_SITL_PARAMS"])] if os.environ.get("ARDUPILOT_SITL_PARAMS") else []
    places += [binary.parent, binary.parent.parent / "run"]
    for place in places:
        if (place / "copter.parm").is_file():
            return place / "copter.parm"
    raise SitlError(f"no copter.parm in {', '.join(map(str, places))} (copy Tools/autotest/default_params/"
                    "copter.parm from the ArduPilot tree)")


def ports_free(ports=SITL_PORTS) -> bool:
    for port in ports:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True



class ArduCopterSitl:
    """One `arducopter` process in a folder of its own, with the ship at ship_speed_mps on a circle of
    ship_circle_m diameter (SIM_SHIP_PSIZE; ship.parm's 24 m unless given)."""

    def __init__(self, binary: Path | str, ship_speed_mps: float = 0.5, speedup: float = 1.0,
                 ship_circle_m: float | None = None):
        self.binary = Path(binary)
        if not (self.binary.is_file() and os.access(self.binary, os.X_OK)):
            raise SitlError(f"{self.binary}: not an executable arducopter binary")
        if not ports_free():
            raise SitlError(f"TCP ports {', '.join(map(str, SITL_PORTS))} are in use (another SITL running?)")
        self.speedup = speedup
        self._dir = tempfile.TemporaryDirectory(prefix="arducopter-sitl-")
        folder = Path(self._dir.name)
        shutil.copy(copter_parm(self.binary), folder / "copter.parm")
        for name in ("rangefinder.parm", "ship.parm"):
            shutil.copy(PARAMS_DIR / name, folder / name)
        size = "" if ship_circle_m is None else f"SIM_SHIP_PSIZE {ship_circle_m:g}\n"
        (folder / "speed.parm").write_text(f"SIM_SHIP_SPEED {ship_speed_mps:g}\n{size}")
        self.log = open(folder / "sitl.log", "w")
        self.proc = subprocess.Popen(
            [str(self.binary), "--model", "+", "--speedup", f"{speedup:g}", "-I0", "-w", "--home", "40.0,-3.0,600,0",
             "--defaults", "copter.parm,rangefinder.parm,ship.parm,speed.parm"],
            cwd=folder, stdout=self.log, stderr=subprocess.STDOUT)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        self._dir.cleanup()


def _gps_off_in_tracking(attach: Attach, delay_s: float, echo):
    """An echo that, on the companion's first `-> TRACKING`, turns the SITL's GPS off delay_s later."""
    started = threading.Event()

    def gps_off() -> None:
        try:
            ok = attach.set_param("SIM_GPS1_ENABLE", 0)
        except OSError:                      # the run ended first
            ok = False
        echo(f"sitl-mock demo: SIM_GPS1_ENABLE 0 {'sent' if ok else 'NOT sent: attach not connected'}")

    def watch(line: str) -> None:
        echo(line)
        if "-> TRACKING" in line and not started.is_set():
            started.set()
            timer = threading.Timer(delay_s, gps_off)
            timer.daemon = True
            timer.start()
    return watch


class _LinkOutage:
    """An echo that, on the companion's first `-> TRACKING`, silences its link to the SITL (the relay) delay_s
    later for duration_s, and says how fast the vehicle and the deck went (the attach's truth) 1 s before the
    silence ended: GUID_TIMEOUT (3 s) should have stopped the vehicle by then, the deck driving on."""

    def __init__(self, relay: Relay, attach: Attach, delay_s: float, duration_s: float, echo):
        self.relay, self.attach, self.delay_s, self.duration_s, self.echo = relay, attach, delay_s, duration_s, echo
        self._started = threading.Event()

    def __call__(self, line: str) -> None:
        self.echo(line)
        if "-> TRACKING" in line and not self._started.is_set():
            self._started.set()
            threading.Thread(target=self._outage, daemon=True).start()

    def _speeds(self) -> str:
        t = self.attach.sitl_time_s()
        v = self.attach.vehicle_at(t) if t is not None else None
        d = self.attach.deck_at(t) if t is not None else None
        if v is None or d is None:
            return "no truth"
        return (f"vehicle {math.hypot(v.vn, v.ve):.2f} m/s, deck {math.hypot(d.vn, d.ve):.2f} m/s, "
                f"{math.hypot(v.north - d.north, v.east - d.east):.1f} m apart")

    def _outage(self) -> None:
        time.sleep(self.delay_s)
        self.relay.silent()
        self.echo(f"sitl-mock demo: link silent for {self.duration_s:g} s ({self._speeds()})")
        time.sleep(max(self.duration_s - 1.0, 0.0))
        self.echo(f"sitl-mock demo: 1 s before the link is back: {self._speeds()}")
        time.sleep(min(self.duration_s, 1.0))
        self.relay.resume()
        self.echo("sitl-mock demo: link back")


def run_ardupilot_demo(binary: Path | str, cycles: int = 3, ship_speed_mps: float = 0.5, config: str = "ardupilot",
                       echo=print, timeout_s: float | None = None,
                       ship_circle_m: float = SHIP_CIRCLE_M, log_dir: Path | None = None,
                       gps_off_in_tracking_s: float | None = None,
                       link_outage_in_tracking: tuple[float, float] | None = None) -> tuple[bool, str]:
    """Fly `cycles` on the real SITL; (every cycle landed on the deck and rode away on it, the summary line). The
    companion's flight logs go to log_dir, or to a temporary folder removed at the end. gps_off_in_tracking_s:
    the SITL's GPS is turned off (SIM_GPS1_ENABLE 0, for good) that long after the companion first says TRACKING.
    link_outage_in_tracking (delay, duration): the companion's link to the SITL goes through a relay, silent
    for duration seconds from delay seconds after the companion first says TRACKING."""
    if gps_off_in_tracking_s is not None and link_outage_in_tracking is not None:
        raise ValueError("one fault a run: a GPS off or a link outage")
    wall0 = time.monotonic()
    sitl = ArduCopterSitl(binary, ship_speed_mps, ship_circle_m=ship_circle_m)
    attach = companion = relay = None
    own_dir = tempfile.TemporaryDirectory(prefix="companion-sitl-") if log_dir is None else None
    log_dir = Path(own_dir.name) if own_dir is not None else log_dir
    try:
        port = SITL_PORTS[0]
        if link_outage_in_tracking is not None:
            relay = Relay(("127.0.0.1", SITL_PORTS[0]))
            port = relay.port
        command = [sys.executable, "-m", "companion.cli", "run", "--connect", f"tcp:127.0.0.1:{port}", "--config",
                   config, "--mission", "cycles", "--cycles", str(cycles), "--log-dir", str(log_dir)]
        echo(f"sitl-mock demo: ArduCopter SITL {binary}, ship {ship_speed_mps:g} m/s on a {ship_circle_m / 2:g} m "
             "circle")
        attach = Attach(frame_port=0, printer=lambda line: echo("attach: " + line))
        host, port = attach.frame_address
        command += ["--camera", f"sim:{host}:{port}"]
        echo("sitl-mock demo: starting " + " ".join(command[2:]))
        watch = echo
        if gps_off_in_tracking_s is not None:
            watch = _gps_off_in_tracking(attach, gps_off_in_tracking_s, echo)
        elif relay is not None:
            watch = _LinkOutage(relay, attach, *link_outage_in_tracking, echo)
        companion = CompanionProcess(command, watch)
        attach.start()                       # 5763 opens once the companion is on 5760
        code = companion.wait(timeout_s if timeout_s is not None else BOOT_S + CYCLE_S * cycles)
        deadline = time.monotonic() + RIDE_JUDGED_S     # the last landing's ride is judged 5 s after its disarm
        while any(td.outcome == "pending" for td in attach.touchdowns) and time.monotonic() < deadline:
            time.sleep(0.2)
        attach.stop()
    finally:
        if companion is not None:
            companion.kill()
        if attach is not None:
            attach.close()
        if relay is not None:
            relay.close()
        sitl.stop()
        if own_dir is not None:
            own_dir.cleanup()
    tds = attach.touchdowns
    landed = [td for td in tds if td.on_deck and td.t_disarm_s is not None and td.rode_away]
    errors = [td.error_m for td in landed]
    reloc = companion.mission.group(3) if companion.mission else "?"
    e = attach.errors
    td = f"touchdown error mean {sum(errors) / len(errors):.3f} m max {max(errors):.3f} m" if errors else \
        "no landing on the deck"
    ok = code == 0 and len(landed) == cycles
    summary = (f"demo {'OK' if ok else 'FAILED'} (ArduCopter SITL, ship {ship_speed_mps:g} m/s, radius "
               f"{ship_circle_m / 2:g} m): {len(landed)}/{cycles} "
               f"landed on the platform ({len(tds)} contacts), {reloc} re-localizations, MAE x {e.mae_x:.3f} m "
               f"y {e.mae_y:.3f} m, {td}; {time.monotonic() - wall0:.0f} s; companion exit {code}")
    return ok, summary

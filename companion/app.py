"""`companion run`: the flight service, the asyncio shell around the pure core (DESIGN.md "Data flow").

One event loop runs the I/O: the MAVLink link (reader, heartbeat, setpoint
stream, commands), the camera reader, operator signals, the flight log and
the systemd watchdog. The control loop takes the newest frame (stale ones are
dropped and counted by the camera reader), pairs it with the telemetry of its
capture time, and hands both, with the health of its inputs and the operator
commands that came in, to the core's `Supervisor` (companion/core/supervisor.py,
which holds every rule: who is in control, holds, takeover, battery, camera
loss, preflight, touchdown and disarm). The step runs in a worker thread, so
vision never holds up the event loop: the MAVLink reader and the setpoint
stream keep their rate while a frame is being processed (OpenCV releases the
GIL; pure-Python work is time-sliced). The service then carries out the
decision: the setpoint goes to the stream, requests become acked MAVLink
commands, acknowledgements and status texts go to the ground station.

Time: every time here is on the autopilot's timeline (the link's
`autopilot_time`), so a simulator running N times faster is flown unchanged.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import resource
import signal as signals
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from companion import sd_notify
from companion.camera import CameraError, CameraReader, Frame
from companion.config import CompanionConfig
from companion.core.cycle_mission import CycleMission
from companion.core.mission import Signal, State
from companion.core.requests import AutopilotRequest, Disarm
from companion.core.supervisor import Decision, Health, OperatorCommand, Severity, StepInputs, Supervisor
from companion.flight_log import BackgroundRecorder, FlightLog, Recorder, RecordingError
from companion.mavlink.connection import LinkError, parse_connection
from companion.mavlink.link import MavlinkLink, OperatorSignal
from companion.mavlink.signing import Signing, SigningError, SigningState
from companion.process_status import resident_mb

log = logging.getLogger("companion")

EXIT_OK, EXIT_FAILED = 0, 1
FRAME_WAIT_S = 0.1            # wall seconds to wait for a frame before stepping without one
RECONNECT_DELAY_S = 1.0


@dataclass
class Stats:
    """Figures for the exit report: frame-to-setpoint latency, step cost, frames, CPU."""

    capture_to_setpoint_s: deque = field(default_factory=lambda: deque(maxlen=20000))   # autopilot time
    arrival_to_setpoint_s: deque = field(default_factory=lambda: deque(maxlen=20000))   # wall clock
    step_wall_s: deque = field(default_factory=lambda: deque(maxlen=20000))
    frames: int = 0
    steps_without_frame: int = 0
    relocalizations: int = 0

    def report(self, wall_s: float, camera: CameraReader | None) -> str:
        def pct(values, q):
            return f"{1000 * float(np.percentile(values, q)):.1f}" if values else "-"
        cpu = resource.getrusage(resource.RUSAGE_SELF)
        cpu_pct = 100.0 * (cpu.ru_utime + cpu.ru_stime) / wall_s if wall_s > 0 else math.nan
        dropped = camera.dropped if camera is not None else 0
        skipped = camera.skipped if camera is not None else 0
        lat, step = list(self.capture_to_setpoint_s), list(self.step_wall_s)
        arrival = list(self.arrival_to_setpoint_s)
        return (f"frames {self.frames} (dropped {dropped}, never received {skipped}, "
                f"steps without a frame {self.steps_without_frame}); "
                f"arrival-to-setpoint median {pct(arrival, 50)} ms p99 {pct(arrival, 99)} ms; "
                f"capture-to-setpoint median {pct(lat, 50)} ms p99 {pct(lat, 99)} ms (autopilot time); "
                f"step median {pct(step, 50)} ms p99 {pct(step, 99)} ms; CPU {cpu_pct:.0f}% of one core")


class _LinkLost(Exception):
    pass


class Service:
    """The flight service over one autopilot link and one camera; `run()` until stopped or done."""

    def __init__(self, config: CompanionConfig, connect: str, camera_source: str, mission: str = "wait",
                 cycles: int | None = None, log_dir: Path | None = None, record_dir: Path | None = None,
                 handle_signals: bool = True):
        self.config = config
        s = config.service
        self.handle_signals = handle_signals        # SIGINT/SIGTERM; only in the main thread
        self.connect = connect
        self.signing = _signing(s.link.signing)
        self.camera_config = dataclasses.replace(s.camera, source=camera_source)
        cycle_config = config.cycles if cycles is None else dataclasses.replace(config.cycles, attempts=cycles)
        self.supervisor = Supervisor(config, s.safety, CycleMission(cycle_config) if mission == "cycles" else None)
        self.flight_log = FlightLog(log_dir or Path(s.log.folder), s.log.max_bytes_per_flight,
                                    s.log.max_total_bytes)
        self.recorder = BackgroundRecorder(Recorder(record_dir, s.log.record_max_bytes)) \
            if record_dir is not None else None
        self.stats = Stats()
        self.link: MavlinkLink | None = None
        self.camera: CameraReader | None = None
        self._camera_task: asyncio.Task | None = None
        self._vision = ThreadPoolExecutor(max_workers=1, thread_name_prefix="companion-step")
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._requests: dict[type, asyncio.Task] = {}
        self._last_status_t = -math.inf
        self._alive_mono = time.monotonic()
        self._health_mono = time.monotonic()
        self._last_seq: int | None = None
        self._flight_open = False
        self._streaming = False

    @property
    def streaming(self) -> bool:
        """Setpoints are going out (the supervisor's decision, carried out on the link)."""
        return self._streaming

    # -- life cycle -------------------------------------------------------------------------------------
    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        handled = (signals.SIGINT, signals.SIGTERM) if self.handle_signals else ()
        for sig in handled:
            loop.add_signal_handler(sig, self.stop, f"signal {signals.Signals(sig).name}")
        wall0 = time.monotonic()
        watchdog = asyncio.create_task(self._watchdog())
        try:
            return await self._serve()
        finally:
            watchdog.cancel()
            for sig in handled:
                loop.remove_signal_handler(sig)
            await self._shutdown()
            self._vision.shutdown(wait=True)
            log.info("%s", self.stats.report(time.monotonic() - wall0, self.camera))

    def stop(self, reason: str = "stopped") -> None:
        self._stop_reason = reason
        self._stop.set()

    async def _serve(self) -> int:
        while not self._stop.is_set():
            link = await self._connect()
            if link is None:
                return EXIT_OK if self._stop.is_set() else EXIT_FAILED
            self.link = link
            if self.camera is None:
                self.camera = CameraReader(self.camera_config, clock=link.autopilot_time)
                self._camera_task = asyncio.create_task(self._start_camera())
            sd_notify.notify("READY=1")
            try:
                done = await self._fly()
            except _LinkLost as exc:
                log.error("autopilot link lost (%s): no commands until it is back", exc)
                self.supervisor.link_lost(-math.inf)
                self._stop_streaming()
                link.close()
                self.link = None
                sd_notify.notify("STATUS=autopilot link lost, reconnecting")
                await self._sleep(RECONNECT_DELAY_S)
                continue
            if done:
                return EXIT_OK
        return EXIT_OK

    async def _connect(self) -> MavlinkLink | None:
        s = self.config.service.link
        loop = asyncio.get_running_loop()
        deadline = loop.time() + s.connect_timeout_s
        while not self._stop.is_set():
            link = MavlinkLink(self.connect, source_component=s.component_id, ack_timeout_s=s.ack_timeout_s,
                               command_attempts=s.command_attempts, signing=self.signing, autopilot=s.autopilot)
            try:
                await link.connect(timeout_s=max(1.0, min(5.0, deadline - loop.time())))
                link.keep_streams()
                await link.wait_for_clock(timeout_s=max(1.0, min(5.0, deadline - loop.time())))
                log.info("connected to the autopilot on %s (system %d, %s profile)", link.spec, link.target[0],
                         link.profile.name)
                self.supervisor.use_profile(link.profile)
                await self._check_parameters(link)
                return link
            except LinkError as exc:
                link.close()
                if loop.time() >= deadline:
                    log.error("%s; giving up after %g s", exc, s.connect_timeout_s)
                    return None
                log.warning("%s; retrying", exc)
                await self._sleep(RECONNECT_DELAY_S)
        return None

    async def _check_parameters(self, link: MavlinkLink) -> None:
        """Read the parameters the profile names and warn, loudly, about settings that end badly: PX4's that end
        in RTL when the companion stops (a handover to a hold cannot happen after a crash or a kill -9),
        ArduCopter's climb-rate scale of attitude targets when it differs from the companion's."""
        values = {}
        for name in link.profile.preflight_params:
            try:
                values[name] = await link.read_param(name)
            except LinkError as exc:
                log.warning("parameter %s not read: %s", name, exc)
        if values:
            log.info("autopilot parameters: %s", ", ".join(f"{k} {v:g}" for k, v in values.items()))
        for problem in link.profile.parameter_problems(values, self.config.control):
            log.warning("autopilot setting: %s", problem)
            self._say("WARNING", problem)

    async def _start_camera(self) -> None:
        """Open the camera, retrying until it opens: a takeoff is refused until frames come."""
        while not self._stop.is_set():
            try:
                await self.camera.start(timeout_s=5.0)
                log.info("camera %s open", self.camera.spec)
                return
            except CameraError as exc:
                log.warning("camera: %s; retrying", exc)
                await self._sleep(RECONNECT_DELAY_S)

    def _log_health(self) -> None:
        """One line for a long run's watcher (the soak over the wire counts its tasks): a count that grows is a
        leak."""
        log.info("health: %d asyncio tasks, RSS %.1f MB, %d frames, %d steps without a frame",
                 len(asyncio.all_tasks()), resident_mb(), self.stats.frames, self.stats.steps_without_frame)

    async def _sleep(self, seconds: float) -> None:
        self._alive_mono = time.monotonic()       # waiting to reconnect is alive, for the watchdog
        try:
            await asyncio.wait_for(self._stop.wait(), seconds)
        except asyncio.TimeoutError:
            pass

    async def _watchdog(self) -> None:
        interval = sd_notify.watchdog_interval_s()
        if interval is None:
            return
        while True:
            await asyncio.sleep(interval / 2)
            # Only a control loop that still steps (or a reconnect that still tries) keeps the service alive.
            if time.monotonic() - self._alive_mono < interval / 2:
                sd_notify.notify("WATCHDOG=1")

    async def _shutdown(self) -> None:
        link = self.link
        if self._camera_task is not None:
            self._camera_task.cancel()
        if link is not None and link.connected:
            now = link.autopilot_time()
            self._carry_out(link, self.supervisor.stop(now, link.telemetry_at(now),
                                                       self._stop_reason or "stopping"))
            pending = [t for t in self._requests.values() if not t.done()]
            if pending:
                await asyncio.wait(pending, timeout=3.0)
            self._say("INFO", "companion stopped")
        self.flight_log.end_flight()
        if self.recorder is not None:
            self.recorder.close()
            r = self.recorder.recorder
            log.info("recording in %s: %d frames written, %d skipped (queue full), %d past its cap", r.folder,
                     r.frames_written, self.recorder.frames_skipped, r.frames_dropped)
        if self.camera is not None:
            self.camera.stop()
        if link is not None:
            await asyncio.sleep(0.05)     # let the last messages leave
            link.close()
            await link.wait_closed()

    # -- the control loop ---------------------------------------------------------------------------------
    async def _fly(self) -> bool:
        """Fly until stopped (False) or the cycle mission is done (True); _LinkLost if the link goes."""
        link = self.link
        loop = asyncio.get_running_loop()
        await self._wait_for_state(link)
        now = link.autopilot_time()
        self._carry_out(link, self.supervisor.start(now, link.telemetry_at(now)))
        while not self._stop.is_set():
            self._check_link(link)
            frame = await self.camera.next_frame(self._last_seq, FRAME_WAIT_S) if self.camera else None
            self._check_link(link)
            now = link.autopilot_time()
            fresh = frame is not None and frame.seq != self._last_seq
            if fresh:
                self._last_seq = frame.seq
            t = frame.t if fresh else now
            telemetry = link.telemetry_at(t)
            inputs = StepInputs(t, telemetry, self._health(link, now), frame.image if fresh else None,
                                self._operator_commands(link), frame_latency_s=max(now - t, 0.0))
            start = time.monotonic()
            decision = await loop.run_in_executor(self._vision, self.supervisor.step, inputs)
            self._alive_mono = time.monotonic()
            self.stats.step_wall_s.append(self._alive_mono - start)
            if self._alive_mono - self._health_mono >= self.config.service.log.health_period_s:
                self._health_mono = self._alive_mono
                self._log_health()
            self._check_link(link)
            if fresh:
                self.stats.frames += 1
                if self.recorder is not None:
                    self.recorder.write(frame, telemetry)
            else:
                self.stats.steps_without_frame += 1
            self._carry_out(link, decision, frame if fresh else None, telemetry)
            if self.supervisor.done and not self._armed(link):
                self._report_cycles()
                return True
        return False

    async def _wait_for_state(self, link: MavlinkLink, timeout_s: float = 3.0) -> None:
        """The vehicle's arming and landed state before deciding where the mission stands."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while (link.vehicle is None or link.vehicle.landed_state == 0) and loop.time() < deadline:
            self._check_link(link)
            await asyncio.sleep(0.02)

    def _check_link(self, link: MavlinkLink) -> None:
        if not link.connected:
            raise _LinkLost("closed")
        if link.heartbeat_age_s() > self.config.service.link.heartbeat_timeout_s:
            raise _LinkLost(f"no heartbeat for {link.heartbeat_age_s():.1f} s")

    def _health(self, link: MavlinkLink, now: float) -> Health:
        position, rangefinder, battery, ekf, gps = link.local_position, link.rangefinder, link.battery, link.ekf, link.gps
        return Health(
            heartbeat_age_s=link.heartbeat_age_s(),
            vehicle_known=link.vehicle is not None,
            position_age_s=now - position.t if position is not None else math.inf,
            ekf_problem=ekf.problem if ekf is not None else None,
            gps_problem=gps.problem if gps is not None else None,
            ekf_report_age_s=now - ekf.t if ekf is not None and ekf.t is not None else 0.0,
            gps_report_age_s=now - gps.t if gps is not None and gps.t is not None else 0.0,
            range_age_s=abs(now - rangefinder.t) if rangefinder is not None else math.inf,
            range_min_m=rangefinder.min_m if rangefinder is not None else 0.0,
            frame_age_s=self.camera.frozen_for_s(now) if self.camera is not None else math.inf,
            battery_pct=battery.remaining_pct if battery is not None else None,
        )

    def preflight(self) -> list[str]:
        """Why a takeoff from the deck would be refused now; empty if it would be accepted."""
        link = self.link
        if link is None or not link.connected:
            return ["no autopilot link"]
        now = link.autopilot_time()
        return self.supervisor.preflight(StepInputs(now, link.telemetry_at(now), self._health(link, now)))

    @staticmethod
    def _operator_commands(link: MavlinkLink) -> tuple[OperatorCommand, ...]:
        commands = []
        while not link.signals.empty():
            sig: OperatorSignal = link.signals.get_nowait()
            commands.append(OperatorCommand(Signal(sig.name), (sig.source_system, sig.source_component),
                                            sig.command))
        return tuple(commands)

    # -- carrying out a decision ----------------------------------------------------------------------------
    def _carry_out(self, link: MavlinkLink, decision: Decision, frame: Frame | None = None,
                   telemetry=None) -> None:
        for ack in decision.acks:
            c = ack.command
            link.ack_command(c.command_id, ack.result.value, c.source)
            log.info("operator signal %s from %d/%d: %s%s", c.signal.value, *c.source, ack.result.value,
                     f" ({ack.reason})" if ack.reason else "")
        for change in decision.transitions:
            if change.after == State.RELOCALIZING:
                self.stats.relocalizations += 1
        for text in decision.texts:
            log.log(logging.WARNING if text.severity == Severity.WARNING else logging.INFO, "t=%.2f %s", decision.t,
                    text.text)
            self._say(text.severity.value, text.text)
        for request in decision.requests:
            self._perform(link, request)
        if decision.setpoint is not None or decision.attitude is not None:
            if not self._streaming:
                s = self.config.service.link
                link.stream_setpoints(s.setpoint_rate_hz, s.setpoint_hold_s)
                self._streaming = True
            if decision.attitude is not None:
                link.send_attitude(decision.attitude)
            else:
                link.send_velocity_level(*decision.setpoint, anchor=decision.anchor)
            if frame is not None:
                self.stats.capture_to_setpoint_s.append(link.autopilot_time() - frame.t)
                if frame.arrived_mono is not None:
                    self.stats.arrival_to_setpoint_s.append(time.monotonic() - frame.arrived_mono)
        elif self._streaming:
            self._stop_streaming()
        if decision.error_m is not None and \
                decision.t - self._last_status_t >= 1.0 / self.config.service.log.status_rate_hz:
            self._last_status_t = decision.t
            link.send_named_float("err_xy", decision.error_m)
        command = decision.command
        if command is not None:
            if command.state == State.LANDED:
                self._end_flight()
            elif not self._flight_open:
                self.flight_log.start_flight(datetime.now())
                self._flight_open = True
            if self._flight_open:
                self.flight_log.write(command, telemetry)

    def _stop_streaming(self) -> None:
        if self.link is not None and self.link.connected:
            self.link.stop_streaming()
        self._streaming = False

    def _say(self, severity: str, text: str) -> None:
        if self.link is None or not self.link.connected:
            return
        try:
            self.link.send_statustext(severity, text)
        except LinkError as exc:
            log.warning("STATUSTEXT not sent: %s", exc)

    def _perform(self, link: MavlinkLink, request: AutopilotRequest) -> None:
        task = self._requests.get(type(request))
        if task is not None and not task.done():
            return
        self._requests[type(request)] = asyncio.create_task(self._command(link, request))

    async def _command(self, link: MavlinkLink, request: AutopilotRequest) -> None:
        try:
            result = await link.perform(request)
        except LinkError as exc:
            log.warning("%s: %s", request, exc)
            return
        if not result.accepted and isinstance(request, Disarm) and not self._armed(link):
            # PX4 disarms itself after landing (COM_DISARM_LAND): a refused disarm of a disarmed vehicle is fine.
            log.info("%s (%s): %s, and the vehicle is already disarmed", result.command, request, result.result)
            return
        event = " (an EVENT came alongside: the autopilot's reason, which pymavlink cannot decode)" \
            if not result.accepted and link.event_since(2.0) else ""
        log.log(logging.INFO if result.accepted else logging.WARNING, "%s (%s): %s%s", result.command, request,
                result.result, event)

    def _end_flight(self) -> None:
        if self._flight_open:
            self.flight_log.end_flight()
            self._flight_open = False

    @staticmethod
    def _armed(link: MavlinkLink) -> bool:
        return link.vehicle is not None and link.vehicle.armed

    def _report_cycles(self) -> None:
        attempts = self.supervisor.cycles.attempts
        touchdowns = sum(1 for a in attempts if a.outcome == "touchdown")
        print(f"mission: {len(attempts)} attempts, {touchdowns} touchdowns, "
              f"{self.stats.relocalizations} re-localizations", flush=True)


def _signing(settings) -> Signing | None:
    """The key, read once, and a state file that can be read and written; SigningError before any flight."""
    if settings is None:
        return None
    signing = Signing.from_settings(settings)
    SigningState.read(signing.state_file)
    folder = signing.state_file.resolve().parent
    if not os.access(folder, os.W_OK):
        raise SigningError(f"signing state {signing.state_file}: cannot write in {folder}")
    return signing


def run_service(args) -> int:
    """`companion run`, from the parsed command line (companion/cli.py)."""
    from companion.config import load_config

    config = load_config(args.config)
    s = config.service
    connect = args.connect or s.link.connect
    parse_connection(connect)
    camera = args.camera or s.camera.source
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="companion: %(levelname)s %(message)s")
    try:
        service = Service(config, connect, camera, args.mission, args.cycles, args.log_dir, args.record)
    except RecordingError as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return asyncio.run(service.run())

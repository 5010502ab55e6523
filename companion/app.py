"""`companion run`: the flight service, the asyncio shell around the pure core (DESIGN.md "Data flow").

One event loop runs everything: the MAVLink link (reader, heartbeat, setpoint
stream, commands), the camera reader, the control step, operator signals, the
flight log and the systemd watchdog. The control loop takes the newest frame
(stale ones are dropped and counted by the camera reader), pairs it with the
telemetry of its capture time, runs one `Pipeline.step` and carries out the
command: the level-frame velocity goes to the setpoint stream, autopilot
requests become acked MAVLink commands, state changes become STATUSTEXTs.

Who is in control: the companion commands the vehicle only between a takeoff
signal and the touchdown, and only while the autopilot is in GUIDED. Any
other mode is the pilot's (or a failsafe's): the service stops sending
setpoints at once and waits for a new takeoff signal, which resumes the
mission from the air (re-localizing first). Safe state: whenever the service
gives up control in flight for its own reasons (camera lost, battery low with
the platform out of view, SIGINT/SIGTERM) it switches the autopilot to
`service.safety.hold_mode` (BRAKE by default, never RTL: home is where the
vehicle armed, and the platform has moved on).

Time: every time here is on the autopilot's timeline (the link's
`autopilot_time`), so a simulator running N times faster is flown unchanged.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import resource
import signal as signals
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from companion import sd_notify
from companion.camera import CameraError, CameraReader, Frame
from companion.config import CompanionConfig
from companion.cycle_mission import CycleMission
from companion.flight_log import BackgroundRecorder, FlightLog, Recorder, RecordingError
from companion.link import LinkError, MavlinkLink, OperatorSignal, parse_connection
from companion.mission import LANDED_ON_GROUND, MODE_GUIDED, AutopilotRequest, State
from companion.pipeline import Command, Observation, Pipeline, initial_state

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
        self.camera_config = dataclasses.replace(s.camera, source=camera_source)
        cycle_config = config.cycles if cycles is None else dataclasses.replace(config.cycles, attempts=cycles)
        self.cycles = CycleMission(cycle_config) if mission == "cycles" else None
        self.flight_log = FlightLog(log_dir or Path(s.log.folder), s.log.max_bytes_per_flight,
                                    s.log.max_total_bytes)
        self.recorder = BackgroundRecorder(Recorder(record_dir, s.log.record_max_bytes)) \
            if record_dir is not None else None
        self.stats = Stats()
        self.link: MavlinkLink | None = None
        self.camera: CameraReader | None = None
        self.pipeline = Pipeline(config)
        self.in_control = False           # between takeoff signal and touchdown, while GUIDED is ours
        self.suspended = False            # airborne, not ours: waiting for a takeoff signal to resume
        self.battery_low = False
        self.pending: set[str] = set()    # operator signals latched until the mission takes them
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._requests: dict[str, asyncio.Task] = {}
        self._last_status_t = -math.inf
        self._alive_mono = time.monotonic()
        self._refusal: str | None = None
        self._last_t = -math.inf
        self._last_seq: int | None = None
        self._flight_open = False
        self._streaming = False
        self._touched_down = False        # LANDED by the mission's own touchdown: its disarm requests go out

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
                asyncio.create_task(self._start_camera())
            sd_notify.notify("READY=1")
            try:
                done = await self._fly()
            except _LinkLost as exc:
                log.error("autopilot link lost (%s): no commands until it is back", exc)
                self._release(hold=False)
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
                               command_attempts=s.command_attempts)
            try:
                await link.connect(timeout_s=max(1.0, min(5.0, deadline - loop.time())))
                await link.request_streams()
                log.info("connected to the autopilot on %s (system %d)", link.spec, link.target[0])
                return link
            except LinkError as exc:
                link.close()
                if loop.time() >= deadline:
                    log.error("%s; giving up after %g s", exc, s.connect_timeout_s)
                    return None
                log.warning("%s; retrying", exc)
                await self._sleep(RECONNECT_DELAY_S)
        return None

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
        if link is not None and link.connected:
            if self.in_control:
                self._release(hold=True, why=f"{self._stop_reason or 'stopping'}")
            pending = [t for t in self._requests.values() if not t.done()]
            if pending:
                await asyncio.wait(pending, timeout=3.0)
            try:
                link.send_statustext("INFO", "companion stopped")
            except LinkError:
                pass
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

    # -- the control loop ---------------------------------------------------------------------------------
    async def _fly(self) -> bool:
        """Fly until stopped (False) or the cycle mission is done (True); _LinkLost if the link goes."""
        link = self.link
        await self._wait_for_state(link)
        telemetry = link.telemetry_at(link.autopilot_time())
        state = initial_state(telemetry)
        ours = telemetry.mode == MODE_GUIDED          # in GUIDED nobody else is flying it: resume
        self._restart_pipeline(state)
        if state != State.LANDED:
            self.in_control, self.suspended = ours, not ours
            self._say("WARNING", f"airborne at start: {'re-localizing' if ours else 'waiting for takeoff signal'}")
            if ours:
                self._take_control()
        else:
            self.in_control = self.suspended = False
        while not self._stop.is_set():
            self._check_link(link)
            frame = await self.camera.next_frame(self._last_seq, FRAME_WAIT_S) if self.camera else None
            self._check_link(link)
            now = link.autopilot_time()
            if self.suspended and not self._armed(link):
                self.suspended = False                  # landed and disarmed while not ours
                self._restart_pipeline(State.LANDED)
                self._end_flight()
            self._handle_signals(link, now)
            self._check_camera(now)
            self._check_battery(now)
            command = self._step(link, frame, now)
            if command is not None:
                self._apply(link, command, frame)
            if self.cycles is not None and self.cycles.done and self.pipeline.state == State.LANDED \
                    and not self._armed(link):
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

    def _step(self, link: MavlinkLink, frame: Frame | None, now: float) -> Command | None:
        fresh = frame is not None and frame.seq != self._last_seq
        if fresh:
            self._last_seq = frame.seq
        if self.suspended:
            return None
        t = max(frame.t if fresh else now, self._last_t)
        self._last_t = t
        telemetry = link.telemetry_at(t)
        mission_signals = set(self.pending)
        if self.cycles is not None:
            mission_signals |= self._cycle_signals(link, t)
        before = self.pipeline.state
        start = time.monotonic()
        command = self.pipeline.step(Observation(t, telemetry, frame.image if fresh else None,
                                                 signals=frozenset(mission_signals)))
        self._alive_mono = time.monotonic()
        self.stats.step_wall_s.append(self._alive_mono - start)
        if fresh:
            self.stats.frames += 1
            if self.recorder is not None:
                self.recorder.write(frame, telemetry)
        else:
            self.stats.steps_without_frame += 1
        if command.state != before:
            self._touched_down = before == State.LANDING and command.state == State.LANDED
            if command.state == State.RELOCALIZING:
                self.stats.relocalizations += 1
        if self.cycles is not None:
            self.cycles.observe(t, command.state)
        self._consume_signals(command)
        if command.state == State.LANDED:
            self._end_flight()
        elif not self._flight_open:
            self._start_flight()
        if self._flight_open:
            self.flight_log.write(command, telemetry)
        return command

    def _cycle_signals(self, link: MavlinkLink, t: float) -> set[str]:
        wanted = set(self.cycles.signals(t))
        if "takeoff" in wanted and not self._cleared_for_takeoff(link, t):
            wanted.discard("takeoff")
        return wanted

    def _consume_signals(self, command: Command) -> None:
        state = command.state
        if state != State.LANDED:
            self.pending.discard("takeoff")
        if state != State.TRACKING:
            self.pending.discard("land")
        if state != State.LANDING:
            self.pending.discard("abort")

    def _apply(self, link: MavlinkLink, command: Command, frame: Frame | None) -> None:
        for event in command.events:
            self._on_event(link, event, command)
        mode = link.vehicle.custom_mode if link.vehicle is not None else None
        if command.state == State.LANDED:
            if self.in_control:
                self.in_control = False
                self._stop_streaming()
        elif not self.in_control and mode == MODE_GUIDED:
            self.in_control = True
        elif self.in_control and mode != MODE_GUIDED:
            self._pilot_took_over(link)
            return
        for request in command.requests:
            # On the ground the core asks to disarm whenever the vehicle is armed; only after its own
            # touchdown is that the companion's call: a pilot who armed by hand keeps the vehicle armed.
            if request.kind != "disarm" or self._touched_down:
                self._perform(link, request)
        if not self.in_control:
            return
        if command.v_level is not None:
            if not self._streaming:
                self._take_control()
            link.send_velocity_level(*command.v_level, command.yaw_rate)
            if frame is not None:
                self.stats.capture_to_setpoint_s.append(link.autopilot_time() - frame.t)
                if frame.arrived_mono is not None:
                    self.stats.arrival_to_setpoint_s.append(time.monotonic() - frame.arrived_mono)
        else:
            self._stop_streaming()
        if command.error_level is not None and command.t - self._last_status_t >= 1.0 / self.config.service.log.status_rate_hz:
            self._last_status_t = command.t
            link.send_named_float("err_xy", float(math.hypot(*command.error_level)))

    def _take_control(self) -> None:
        s = self.config.service.link
        self.link.stream_setpoints(s.setpoint_rate_hz, s.setpoint_hold_s)
        self._streaming = True

    def _stop_streaming(self) -> None:
        if self.link is not None and self.link.connected:
            self.link.stop_streaming()
        self._streaming = False

    def _on_event(self, link: MavlinkLink, event: str, command: Command) -> None:
        log.info("t=%.2f %s", command.t, event)
        self._say("INFO", event.split(":")[0])
        if event.startswith("platform lost"):
            self._say("WARNING", "platform lost: holding at the ceiling")

    def _say(self, severity: str, text: str) -> None:
        if self.link is None or not self.link.connected:
            return
        try:
            self.link.send_statustext(severity, text)
        except LinkError as exc:
            log.warning("STATUSTEXT not sent: %s", exc)

    def _perform(self, link: MavlinkLink, request: AutopilotRequest) -> None:
        task = self._requests.get(request.kind)
        if task is not None and not task.done():
            return
        self._requests[request.kind] = asyncio.create_task(self._command(link, request))

    async def _command(self, link: MavlinkLink, request: AutopilotRequest) -> None:
        try:
            result = await link.perform(request)
        except LinkError as exc:
            log.warning("%s %s: %s", request.kind, request.value if request.value is not None else "", exc)
            return
        level = logging.INFO if result.accepted else logging.WARNING
        log.log(level, "%s %s: %s", result.command, request.value if request.value is not None else "",
                result.result)

    def _start_flight(self) -> None:
        self.flight_log.start_flight(datetime.now())
        self._flight_open = True

    def _end_flight(self) -> None:
        if self._flight_open:
            self.flight_log.end_flight()
            self._flight_open = False

    # -- giving up control --------------------------------------------------------------------------------
    def _release(self, hold: bool, why: str = "") -> None:
        """Stop commanding; with hold, put the autopilot in the safe hold mode."""
        link = self.link
        self.in_control = False
        if link is None or not link.connected:
            return
        self._stop_streaming()
        if hold:
            mode = self.config.service.safety.hold_mode
            self._say("WARNING", f"{why}: {mode}")
            log.warning("%s: switching to %s and waiting for a takeoff signal", why, mode)
            self._perform(link, AutopilotRequest("set_mode", mode))
            self.suspended = self._airborne(link)

    def _pilot_took_over(self, link: MavlinkLink) -> None:
        mode = link.vehicle.mode_name
        self._release(hold=False)
        self.suspended = True
        self._say("WARNING", f"mode {mode}: pilot has control")
        log.warning("the autopilot left GUIDED (now %s): setpoints stopped; send takeoff to resume", mode)

    @staticmethod
    def _airborne(link: MavlinkLink) -> bool:
        return initial_state(link.telemetry_at(link.autopilot_time())) != State.LANDED

    @staticmethod
    def _armed(link: MavlinkLink) -> bool:
        return link.vehicle is not None and link.vehicle.armed

    def _check_camera(self, now: float) -> None:
        if not self.in_control or self.camera is None:
            return
        frozen = self.camera.frozen_for_s(now)
        if frozen > self.config.service.safety.camera_hold_after_s and self._airborne(self.link):
            self._release(hold=True, why=f"camera: no frame for {frozen:.1f} s")

    def _check_battery(self, now: float) -> None:
        battery = self.link.battery
        if battery is None or battery.remaining_pct is None or self.battery_low:
            return
        if battery.remaining_pct > self.config.service.safety.battery_low_pct:
            return
        self.battery_low = True
        if not self.in_control:
            self._say("WARNING", f"battery low ({battery.remaining_pct:.0f}%)")
            return
        state = self.pipeline.state
        if state == State.LANDING:
            self._say("WARNING", "battery low: landing continues")
        elif state in (State.TRACKING, State.TAKING_OFF) and self._platform_in_view(now):
            self._say("WARNING", "battery low: landing on the platform")
            self.pending.add("land")
        else:
            self._release(hold=True, why="battery low, platform not in view")

    def _platform_in_view(self, now: float) -> bool:
        seen = self.pipeline.mission.m.last_seen_t
        return seen is not None and now - seen <= self.config.mission.loss_timeout_s

    # -- operator signals ---------------------------------------------------------------------------------
    def _handle_signals(self, link: MavlinkLink, now: float) -> None:
        while not link.signals.empty():
            sig = link.signals.get_nowait()
            result, why = self._accept(link, sig, now)
            link.ack_command(sig.command, result, (sig.source_system, sig.source_component))
            log.info("operator signal %s from %d/%d: %s%s", sig.name, sig.source_system, sig.source_component,
                     result, f" ({why})" if why else "")
            if why:
                self._say("WARNING" if result != "ACCEPTED" else "INFO", f"{sig.name} {result.lower()}: {why}")

    def _accept(self, link: MavlinkLink, sig: OperatorSignal, now: float) -> tuple[str, str]:
        state = self.pipeline.state
        if sig.name == "takeoff":
            if self.suspended and not self._airborne(link):
                self.suspended = False                  # it came down while not ours: start afresh
                self._restart_pipeline(State.LANDED)
            problems = self.preflight(link, now, airborne=self.suspended)
            if problems:
                return "DENIED", "; ".join(problems)
            if self.suspended:
                self.suspended = False
                self._restart_pipeline(State.RELOCALIZING)
                self._perform(link, AutopilotRequest("set_mode", "GUIDED"))
                return "ACCEPTED", "resuming: re-localizing"
            if state != State.LANDED:
                return "TEMPORARILY_REJECTED", f"already flying ({state.value})"
            self.pending.add("takeoff")
            return "ACCEPTED", ""
        if self.suspended:
            return "TEMPORARILY_REJECTED", "not in control: send takeoff to resume"
        if sig.name == "land":
            if state != State.TRACKING:
                return "TEMPORARILY_REJECTED", f"land needs TRACKING, state is {state.value}"
            self.pending.add("land")
            return "ACCEPTED", ""
        if state != State.LANDING:
            return "TEMPORARILY_REJECTED", f"abort needs LANDING, state is {state.value}"
        self.pending.add("abort")
        return "ACCEPTED", ""

    def preflight(self, link: MavlinkLink, now: float, airborne: bool = False) -> list[str]:
        """Why a takeoff (or a resume from the air) must not happen now; empty if it may."""
        s = self.config.service.safety
        problems = []
        if link.heartbeat_age_s() > s.max_heartbeat_age_s:
            problems.append("autopilot heartbeat stale")
        vehicle = link.vehicle
        if vehicle is None:
            problems.append("autopilot state unknown")
        elif not airborne and vehicle.armed and vehicle.landed_state != LANDED_ON_GROUND:
            problems.append("vehicle armed and not on the ground")
        position = link.local_position
        if position is None or now - position.t > s.max_position_age_s:
            problems.append("no local position (EKF)")
        if link.ekf is not None and not link.ekf.healthy:
            problems.append(f"EKF not healthy (flags {link.ekf.flags:#x}, variance {link.ekf.worst_variance:.2f})")
        rangefinder = link.rangefinder
        if rangefinder is None or abs(now - rangefinder.t) > s.max_range_age_s:
            problems.append("rangefinder silent")
        if self.camera is None or self.camera.frozen_for_s(now) > s.max_frame_age_s:
            problems.append("no camera frames")
        battery = link.battery
        if battery is not None and battery.remaining_pct is not None and battery.remaining_pct <= s.battery_low_pct:
            problems.append(f"battery low ({battery.remaining_pct:.0f}%)")
        return problems

    def _cleared_for_takeoff(self, link: MavlinkLink, now: float) -> bool:
        problems = self.preflight(link, now)
        refusal = "; ".join(problems) or None
        if refusal != self._refusal and refusal is not None:
            log.warning("takeoff held: %s", refusal)
            self._say("WARNING", f"takeoff held: {refusal}")
        self._refusal = refusal
        return refusal is None

    def _restart_pipeline(self, state: State) -> None:
        self.pipeline = Pipeline(self.config, state)
        self._last_t = -math.inf

    def _report_cycles(self) -> None:
        attempts = self.cycles.attempts
        touchdowns = sum(1 for a in attempts if a.outcome == "touchdown")
        print(f"mission: {len(attempts)} attempts, {touchdowns} touchdowns, "
              f"{self.stats.relocalizations} re-localizations", flush=True)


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

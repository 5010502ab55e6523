"""The faults table's trials over the wire: the link's and the camera's faults.

The lockstep harness hands the supervisor its telemetry and frames directly, so these faults have nothing to
act on there: no link to lose or delay messages on, no setpoint stream for GUID_TIMEOUT to miss, no heartbeat
to time out, no frame stream to freeze or drop. Here the companion's flight service (companion.app.Service,
on its own event loop in a thread of this process, as `companion run` has it) flies the mock's Runner over TCP
MAVLink and the camera frame stream at WIRE_SPEEDUP times real time, and the Runner injects the trial's faults
when the service reaches the trial's state (the observer, after every physics step, reads the service's
state and its log). The flight, the end of a trial and its verdict are the lockstep trials'
(faults_table.TrialWatch, faults_table.judge), "on the deck" included: 0.5 s before the takeoff signal, the
service connected and its camera open.

A flight over the wire is not deterministic (two processes' worth of threads share the cores); the faults'
own random draws are seeded.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import re
import tempfile
import threading
import time
from pathlib import Path

from companion.app import Service
from companion.config import CompanionConfig, load_config
from companion.core.mission import State
from sitl_mock.lab import faults_table as table
from sitl_mock.sim.scenario import Scenario
from sitl_mock.wire.runner import Runner

_STAMP = re.compile(r"^t=-?\d+(\.\d+)? ")


class _CompanionLog(logging.Handler):
    """The service's log lines, as texts (a decision's text without its "t=..." stamp)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.texts: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.texts.append(_STAMP.sub("", record.getMessage()))


class _Trial:
    """The observer of one wire trial: injects the faults when the service reaches the state, then watches."""

    def __init__(self, trial: table.Trial, runner: Runner, service: Service, log: _CompanionLog):
        self.trial, self.runner, self.service, self.log = trial, runner, service, log
        self.faults = table.faults_for(trial)
        self.watch: table.TrialWatch | None = None
        self.injected_t: float | None = None
        self.touchdowns_before = self.failsafes_before = self.texts_seen = 0
        self.tracking_since: float | None = None
        self.camera_open = False
        self.ended = threading.Event()
        self.error: BaseException | None = None
        self.result: table.TrialResult | None = None

    def __call__(self, world, autopilot) -> None:
        if self.ended.is_set():
            return
        try:
            self._step(world, autopilot)
        except BaseException as exc:       # the Runner's thread must go on; the trial reports it
            self.error = exc
            self.ended.set()

    def _step(self, world, ap) -> None:
        sup = self.service.supervisor
        state = sup.pipeline.state
        texts = self.log.texts[self.texts_seen:]
        self.texts_seen += len(texts)
        if self.watch is None:
            if self.tracking_since is None and state == State.TRACKING:
                self.tracking_since = world.t
            if self._reached(state, texts, world.t):
                self.injected_t = world.t
                self.touchdowns_before, self.failsafes_before = len(world.touchdowns), len(ap.failsafes)
                self.runner.inject(self.faults, self.trial.seed)
                self.watch = table.TrialWatch(world.t, world.t + table.fault_duration_s(self.faults), state.value)
            elif world.t >= table.MAX_SIM_S:
                self.ended.set()
            return
        self.watch.note(state.value, texts)
        if self.watch.done(world, ap, sup.in_control, state) or world.t >= table.MAX_SIM_S:
            self.result = table.judge(
                self.trial, self.injected_t, world, ap, sup.in_control,
                sup.profile.hold_mode(sup.safety.hold_mode), world.touchdowns[self.touchdowns_before:],
                ap.failsafes[self.failsafes_before:], self._summary(), self.watch.max_distance,
                self.watch.max_height, 0.0)
            self.ended.set()

    def _reached(self, state: State, texts: list[str], t: float) -> bool:
        s = self.trial.state
        if s == "tracking":
            return self.tracking_since is not None and t - self.tracking_since >= table.TRACKING_DELAY_S
        if s == "landing":
            return state == State.LANDING
        if s == "final descent":
            return any(text.startswith("final descent from") for text in texts)
        # On the deck: as in lockstep (DECK_INJECT_S, 0.5 s before the takeoff signal), once the camera is open
        # and the service has fitted the autopilot clock's rate (until then it takes the 1 of real hardware, and
        # would time a heartbeat out at half the mock's speed-up).
        self.camera_open |= any(text.startswith("camera ") and text.endswith(" open") for text in texts)
        link = self.service.link
        return self.camera_open and link is not None and link.timeline.fitted and t >= table.DECK_INJECT_S

    def _summary(self) -> str:
        sup = self.service.supervisor
        summary = table.companion_summary(self.watch.states, self.watch.texts,
                                           sup.profile.hold_mode(sup.safety.hold_mode))
        notes = []
        if any(text.startswith("autopilot link lost") for text in self.watch.texts):
            notes.append("link lost, reconnected" if self.service.link is not None else "link lost")
        if any(text.startswith("camera:") for text in self.watch.texts):
            notes.append("camera reopened")
        return summary + (f" [{', '.join(notes)}]" if notes else "")


def run_wire_trial(trial: table.Trial, config: CompanionConfig | None = None) -> table.TrialResult:
    """One trial over the wire; config: the companion's, if not the table's (its cycles are the table's)."""
    wall0 = time.perf_counter()
    scenario = Scenario()
    scenario = dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, rate_hz=table.CAMERA_HZ))
    config = dataclasses.replace(config or load_config(table.CONFIG), cycles=table.CYCLE)
    log = _CompanionLog()
    companion_logger = logging.getLogger("companion")
    companion_logger.addHandler(log)
    if companion_logger.getEffectiveLevel() > logging.INFO:
        companion_logger.setLevel(logging.INFO)
    observer: _Trial | None = None
    runner = Runner(scenario, speedup=table.WIRE_SPEEDUP, endpoints=["tcpin:127.0.0.1:0"], frame_port=0,
                    observer=lambda world, ap: observer(world, ap) if observer is not None else None)
    with tempfile.TemporaryDirectory(prefix="faults-wire-") as log_dir:
        service = Service(config, f"tcp:127.0.0.1:{runner.server.tcp_ports[0]}",
                          f"sim:127.0.0.1:{runner.frame_address[1]}", "cycles", table.CYCLE.attempts,
                          Path(log_dir), handle_signals=False)
        observer = _Trial(trial, runner, service, log)
        loop = asyncio.new_event_loop()
        thread = threading.Thread(target=lambda: loop.run_until_complete(service.run()), daemon=True)
        runner.start()
        thread.start()
        try:
            if not observer.ended.wait(3.0 * table.MAX_SIM_S / table.WIRE_SPEEDUP + 30.0):
                raise RuntimeError(f"{trial}: not over within its wall-time budget (sim t {runner.world.t:.1f} s)")
        finally:
            loop.call_soon_threadsafe(service.stop, "trial over")
            thread.join(10.0)
            runner.stop()
            companion_logger.removeHandler(log)
    if observer.error is not None:
        raise observer.error
    wall_s = time.perf_counter() - wall0
    if observer.injected_t is None:
        return table.TrialResult(trial, None, False, "state never reached", "", "", "-", 0.0, 0.0,
                                 runner.world.t, wall_s)
    return dataclasses.replace(observer.result, wall_s=wall_s)

"""`python -m sitl_mock.lab.faults_table`: inject each fault of the link, the camera, the sensors and the air,
at two sizes, in each state that matters, and write what happened into docs/faults.md.

The link's and the camera's faults are flown over the wire (faults_wire.py: the companion's service and the
mock over TCP MAVLink and the frame stream, at WIRE_SPEEDUP times real time), since they act on what
lockstep does not have; the rest in lockstep, as follows. Every lockstep trial is one flight
(sitl_mock.lab.harness: the real Supervisor against the world and ArduCopter's model, with its EKF failsafe and GUID_TIMEOUT) from the deck, with the `sim` configuration
(the project's default core, hold mode BRAKE) on the simulator's default world (the deck circling at
0.5 m/s, 0.05 rad/s), one takeoff, tracking and landing cycle (the land signal 10 s after takeoff). The
fault's windows start when the flight reaches the state (`STATES`): 2 s into TRACKING, at the land signal,
at the final descent's start, or on the deck 0.5 s before the takeoff signal. A trial ends once the vehicle,
armed after the injection, is disarmed again; or once the fault is over and the companion has been tracking,
in control, for RECOVERED_S (after an aborted landing the one cycle asks for no second one); or at MAX_SIM_S.

Judged by the ground truth after the injection: safe unless the drone touched down off the deck (or
crashed), flew away (more than 10 m horizontally from the deck's centre or 10 m above its top), or was
left airborne by the companion in anything but its hold mode (or a mode an autopilot failsafe chose).
"Who acted" is the autopilot when one of its own failsafes acted (sitl_mock/sim/autopilot.py), else the
companion.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import json
import math
import multiprocessing
import os
import random
import shlex
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from companion.config import CompanionConfig, load_config
from companion.core.cycle_mission import CycleConfig
from companion.core.mission import FinalDescent, State
from sitl_mock.lab.harness import LockstepFlight
from sitl_mock.lab.results import git_commit
from sitl_mock.lab.campaign import machine
from sitl_mock.sim.faults import (BatteryFaults, CameraFaults, EkfFaults, Faults, LinkFaults, RangefinderFaults,
                                  SensorFaultModel, WindFaults)
from sitl_mock.sim.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "faults.md"
CONFIG = "sim"
CYCLE = CycleConfig(attempts=1, land_after_s=10.0, land_after="takeoff", rest_s=1.0, first_takeoff_s=1.0)
MAX_SIM_S = 60.0
# The camera at 30 Hz instead of the simulator's 60: the table's 240 trials share 2 cores with other work, and
# 30 Hz halves the rendering and detection. It is no kinder: the companion gets half the measurements.
CAMERA_HZ = 30.0
FLYAWAY_M = 10.0
DECK_INJECT_S = 0.5          # on the deck: before the first takeoff signal (CYCLE.first_takeoff_s)
TRACKING_DELAY_S = 2.0
RECOVERED_S = 3.0
WIRE_SPEEDUP = 2.0           # the wire trials' simulated seconds per wall second (faults_wire.py)

# Each fault at its two sizes: (what the size is, in words; the faults, windows from the injection).
FAULTS: dict[str, dict[str, tuple[str, Faults]]] = {
    "rangefinder dropout": {
        "nominal": ("no readings for 2 s", Faults(rangefinder=RangefinderFaults(dropouts=(0.0, 2.0)))),
        "severe": ("no readings for 20 s", Faults(rangefinder=RangefinderFaults(dropouts=(0.0, 20.0)))),
    },
    "rangefinder spikes": {
        "nominal": ("10 % of readings off by up to 1 m, for 10 s",
                    Faults(rangefinder=RangefinderFaults(spikes=(0.0, 10.0), spike_pct=10.0, spike_m=1.0))),
        "severe": ("40 % of readings off by up to 3 m, for 20 s",
                   Faults(rangefinder=RangefinderFaults(spikes=(0.0, 20.0), spike_pct=40.0, spike_m=3.0))),
    },
    "EKF unhealthy": {
        "nominal": ("0.6 s unhealthy (variance 1.5, no horizontal position), under the failsafe's 1 s",
                    Faults(ekf=EkfFaults(unhealthy=(0.0, 0.6), variance=1.5, drift_mps=0.2))),
        "severe": ("5 s unhealthy (variance 1.5), position error growing 0.5 m/s",
                   Faults(ekf=EkfFaults(unhealthy=(0.0, 5.0), variance=1.5, drift_mps=0.5))),
    },
    "GPS glitch": {
        "nominal": ("local position off by 2 m for 3 s", Faults(ekf=EkfFaults(glitches=(0.0, 3.0), glitch_m=2.0))),
        "severe": ("local position off by 10 m for 5 s", Faults(ekf=EkfFaults(glitches=(0.0, 5.0), glitch_m=10.0))),
    },
    "GPS loss": {
        "nominal": ("no GPS for 4 s, within the EKF's 7.2 s of dead reckoning (position error growing 0.2 m/s)",
                    Faults(ekf=EkfFaults(gps_losses=(0.0, 4.0), drift_mps=0.2))),
        "severe": ("no GPS for 20 s: no position after 7.2 s, the EKF failsafe 1 s later (the real SITL: 8.2 s)",
                   Faults(ekf=EkfFaults(gps_losses=(0.0, 20.0), drift_mps=0.2))),
    },
    "battery sag": {
        "nominal": ("1 V sag for 5 s, remaining unchanged (mAh counted)",
                    Faults(battery=BatteryFaults(sags=(0.0, 5.0), sag_v=1.0))),
        "severe": ("2.5 V sag for 20 s, remaining reported 85 % lower (below the 20 % threshold)",
                   Faults(battery=BatteryFaults(sags=(0.0, 20.0), sag_v=2.5, sag_remaining_pct=85.0))),
    },
    "wind gust": {
        "nominal": ("3 m/s gust for 5 s (0.5 s rise), from a random bearing",
                    Faults(wind=WindFaults(gusts=(0.0, 5.0), gust_mps=3.0))),
        "severe": ("8 m/s gust for 5 s (0.5 s rise), from a random bearing",
                   Faults(wind=WindFaults(gusts=(0.0, 5.0), gust_mps=8.0))),
    },
    # Over the wire (faults_wire.py): the link's faults act both ways but for the delay (the autopilot's
    # messages to the companion); the heartbeat timeout is 5 s, GUID_TIMEOUT 3 s.
    "link loss, random": {
        "nominal": ("20 % of messages lost each way, for 10 s", Faults(link=LinkFaults(loss_pct=20.0, end_s=10.0))),
        "severe": ("60 % of messages lost each way, for 10 s", Faults(link=LinkFaults(loss_pct=60.0, end_s=10.0))),
    },
    "link loss, bursts": {
        "nominal": ("0.5 s bursts with nothing through, one every 2 s on average, for 10 s",
                    Faults(link=LinkFaults(burst_every_s=2.0, burst_s=0.5, end_s=10.0))),
        "severe": ("2 s bursts with nothing through, one every 3 s on average, for 10 s",
                   Faults(link=LinkFaults(burst_every_s=3.0, burst_s=2.0, end_s=10.0))),
    },
    "link delay": {
        "nominal": ("the autopilot's messages 100-150 ms late, for 10 s",
                    Faults(link=LinkFaults(delay_s=0.1, jitter_s=0.05, end_s=10.0))),
        "severe": ("the autopilot's messages 300-500 ms late, for 10 s",
                   Faults(link=LinkFaults(delay_s=0.3, jitter_s=0.2, end_s=10.0))),
    },
    "link outage": {
        "nominal": ("nothing through for 3 s, then back (under the 5 s heartbeat timeout)",
                    Faults(link=LinkFaults(outages=(0.0, 3.0)))),
        "severe": ("nothing through for 10 s, then back (the link declared lost after 5 s)",
                   Faults(link=LinkFaults(outages=(0.0, 10.0)))),
    },
    "link garbage": {
        "nominal": ("32 random bytes twice a second between the autopilot's messages, for 10 s",
                    Faults(link=LinkFaults(garbage_hz=2.0, garbage_bytes=32, end_s=10.0))),
        "severe": ("512 random bytes 20 times a second between the autopilot's messages, for 10 s",
                   Faults(link=LinkFaults(garbage_hz=20.0, garbage_bytes=512, end_s=10.0))),
    },
    "camera frames dropped": {
        "nominal": ("20 % of frames lost, for 10 s", Faults(camera=CameraFaults(drop_pct=20.0, drops=(0.0, 10.0)))),
        "severe": ("70 % of frames lost, for 10 s", Faults(camera=CameraFaults(drop_pct=70.0, drops=(0.0, 10.0)))),
    },
    "camera frozen": {
        "nominal": ("the same image, newly stamped, for 1 s", Faults(camera=CameraFaults(frozen=(0.0, 1.0)))),
        "severe": ("the same image, newly stamped, for 5 s", Faults(camera=CameraFaults(frozen=(0.0, 5.0)))),
    },
    "camera black": {
        "nominal": ("black frames for 1 s", Faults(camera=CameraFaults(black=(0.0, 1.0)))),
        "severe": ("black frames for 5 s", Faults(camera=CameraFaults(black=(0.0, 5.0)))),
    },
    "camera over-exposed": {
        "nominal": ("frames 2 times brighter (clipped) for 2 s",
                    Faults(camera=CameraFaults(overexposed=(0.0, 2.0), overexposure_gain=2.0))),
        "severe": ("frames 6 times brighter (clipped) for 5 s",
                   Faults(camera=CameraFaults(overexposed=(0.0, 5.0), overexposure_gain=6.0))),
    },
    "camera disconnects": {
        "nominal": ("the frame stream dropped once (the companion reconnects)",
                    Faults(camera=CameraFaults(disconnects=(0.0,)))),
        "severe": ("the frame stream dropped 5 times, 1 s apart",
                   Faults(camera=CameraFaults(disconnects=(0.0, 1.0, 2.0, 3.0, 4.0)))),
    },
}
STATES = ("tracking", "landing", "final descent", "on the deck")


def over_the_wire(fault: str) -> bool:
    """The link's and the camera's faults act only over the wire (faults_wire.py)."""
    faults = FAULTS[fault]["nominal"][1]
    return faults.link.active or faults.camera.active


@dataclass(frozen=True)
class Trial:
    fault: str
    size: str
    state: str
    seed: int


@dataclass(frozen=True)
class TrialResult:
    trial: Trial
    injected_t: float | None          # None: the state was never reached
    safe: bool
    why_unsafe: str
    companion: str                    # what the companion did after the injection
    acted: str                        # "companion" or the autopilot failsafes that acted
    outcome: str
    max_distance_m: float
    max_height_m: float
    sim_s: float
    wall_s: float = 0.0
    commit: str = ""                  # the code it was flown with (a run that goes on from a cache may mix them)


def trials(seeds: int) -> list[Trial]:
    return [Trial(fault, size, state, seed) for fault in FAULTS for size in ("nominal", "severe")
            for state in STATES for seed in range(1, seeds + 1)]


def faults_for(trial: Trial) -> Faults:
    faults = FAULTS[trial.fault][trial.size][1]
    if faults.wind.gusts:       # each trial's gust from its own bearing
        bearing = random.Random(f"gust-{trial.seed}-{trial.state}").uniform(0.0, 360.0)
        faults = dataclasses.replace(faults, wind=dataclasses.replace(faults.wind, gust_from_deg=bearing))
    return faults


@dataclass
class _Injection:
    """A flight stopped where its fault is to be injected (flight None... never reached: injected_t None)."""

    flight: LockstepFlight
    injected_t: float | None
    state: str                        # the companion's state at the injection
    decision: object                  # the last decision seen
    touchdowns_before: int = 0
    failsafes_before: int = 0


def fly_to_injection(state: str, seed: int, config: CompanionConfig | None = None) -> _Injection:
    """The flight up to the moment a fault is injected in `state` (the same for every fault: a run of many
    faults copies it, `run_group`); the companion's config is the table's (CONFIG) unless given."""
    scenario = Scenario()
    scenario = dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, rate_hz=CAMERA_HZ))
    flight = LockstepFlight(scenario, config or load_config(CONFIG), CYCLE, seed, MAX_SIM_S)
    world, ap = flight.world, flight.autopilot
    seen_decision = None
    tracking_since: float | None = None
    while not flight.finished:
        flight.step()
        d = flight.last_decision
        if tracking_since is None and flight.state == State.TRACKING:
            tracking_since = world.t
        if d is not seen_decision and d is not None and _reached(state, d, world.t, tracking_since):
            return _Injection(flight, world.t, d.state.value, d, len(world.touchdowns), len(ap.failsafes))
        if state == "on the deck" and world.t >= DECK_INJECT_S:
            return _Injection(flight, world.t, flight.state.value, d, len(world.touchdowns), len(ap.failsafes))
        seen_decision = d
    return _Injection(flight, None, flight.state.value, seen_decision)


def run_trial(trial: Trial, single_thread: bool = False, config: CompanionConfig | None = None) -> TrialResult:
    """One trial, in lockstep or over the wire (`over_the_wire`); config: the companion's, if not the table's."""
    if single_thread:
        import cv2

        cv2.setNumThreads(1)
    if over_the_wire(trial.fault):
        from sitl_mock.lab.faults_wire import run_wire_trial      # it imports this module

        return run_wire_trial(trial, config)
    wall0 = time.perf_counter()
    return inject_and_fly(fly_to_injection(trial.state, trial.seed, config), trial, wall0)


def run_group(trials_at: list[Trial], single_thread: bool = False) -> list[TrialResult]:
    """Trials of one state and seed: the flight to the injection is flown once and copied for each fault."""
    if single_thread:
        import cv2

        cv2.setNumThreads(1)
    first = trials_at[0]
    assert all((t.state, t.seed) == (first.state, first.seed) for t in trials_at)
    injection = fly_to_injection(first.state, first.seed)
    out = []
    for trial in trials_at:
        wall0 = time.perf_counter()
        out.append(inject_and_fly(copy.deepcopy(injection), trial, wall0))
    return out


def inject_and_fly(injection: _Injection, trial: Trial, wall0: float) -> TrialResult:
    flight, injected_t = injection.flight, injection.injected_t
    world, ap, sup = flight.world, flight.autopilot, flight.supervisor
    hold = sup.profile.hold_mode(flight.supervisor.safety.hold_mode)
    if injected_t is None:
        flight.close()
        return TrialResult(trial, None, False, "state never reached", "", "", "-", 0.0, 0.0, world.t,
                           time.perf_counter() - wall0)
    faults = faults_for(trial)
    world.faults = SensorFaultModel(faults, trial.seed, origin_s=injected_t)
    fault_end = injected_t + fault_duration_s(faults)
    watch = TrialWatch(injected_t, fault_end, injection.state)
    seen_decision = injection.decision
    try:
        while not flight.finished:
            flight.step()
            d = flight.last_decision
            if d is not seen_decision and d is not None:
                seen_decision = d
                watch.note(d.state.value, [t.text for t in d.texts])
            if watch.done(world, ap, sup.in_control, flight.state):
                break
    finally:
        flight.close()
    return judge(trial, injected_t, world, ap, sup.in_control, hold, world.touchdowns[injection.touchdowns_before:],
                 ap.failsafes[injection.failsafes_before:], companion_summary(watch.states, watch.texts, hold),
                 watch.max_distance, watch.max_height, time.perf_counter() - wall0)


class TrialWatch:
    """What a trial follows from its injection on, step by step: the companion's states and texts, the
    largest distance from the deck and height above it, and whether the trial is over (the docstring's rules)."""

    def __init__(self, injected_t: float, fault_end: float, state: str):
        self.injected_t, self.fault_end = injected_t, fault_end
        self.states: list[str] = [state]
        self.texts: list[str] = []
        self.max_distance = self.max_height = 0.0
        self._armed = False
        self._tracking_from: float | None = None

    def note(self, state: str, texts: list[str]) -> None:
        if state != self.states[-1]:
            self.states.append(state)
        self.texts.extend(texts)

    def done(self, world, ap, in_control: bool, state: State) -> bool:
        s, deck = world.truth, world.deck_pose()
        self.max_distance = max(self.max_distance, math.hypot(s.p_world[0] - deck.north, s.p_world[1] - deck.east))
        self.max_height = max(self.max_height, -deck.height_m - float(s.p_world[2]))
        self._armed |= ap.armed
        if self._armed and not ap.armed and world.t - self.injected_t > 1.0:
            return True
        tracking = in_control and state == State.TRACKING and world.t >= self.fault_end
        self._tracking_from = (self._tracking_from if self._tracking_from is not None else world.t) if tracking \
            else None
        return self._tracking_from is not None and world.t - self._tracking_from >= RECOVERED_S \
            and "LANDING" in self.states


def judge(trial: Trial, injected_t: float, world, ap, in_control: bool, hold: str, touchdowns, failsafes,
          companion: str, max_distance: float, max_height: float, wall_s: float) -> TrialResult:
    """A trial's verdict from the ground truth at its end (the rules in the module's docstring)."""
    why = []
    if any(not td.on_deck for td in touchdowns):
        td = next(td for td in touchdowns if not td.on_deck)
        why.append(f"touched down on the ground {math.hypot(*td.offset_deck_m):.1f} m from the deck's centre")
    if any(td.crashed for td in touchdowns):
        why.append("crashed")
    if max_distance > FLYAWAY_M or max_height > FLYAWAY_M:
        why.append(f"flew away ({max_distance:.1f} m off, {max_height:.1f} m up)")
    airborne = world.contact is None and ap.armed
    failsafe_mode = bool(failsafes) and ap.mode.name == "LAND"
    if airborne and not in_control and ap.mode.name != hold and not failsafe_mode:
        why.append(f"left airborne in {ap.mode.name}, not {hold}")
    return TrialResult(
        trial, injected_t, not why, "; ".join(why), companion,
        ", ".join(sorted({name for _, name in failsafes})) or "companion",
        _outcome(world, ap, touchdowns, airborne), max_distance, max_height, world.t, wall_s)


def fault_duration_s(faults: Faults) -> float:
    """When the last window of the faults ends, from the injection."""
    link, camera = faults.link, faults.camera
    flat = (faults.rangefinder.dropouts + faults.rangefinder.spikes + faults.ekf.unhealthy + faults.ekf.glitches
            + faults.battery.sags + faults.wind.gusts + link.outages + camera.drops + camera.frozen + camera.black
            + camera.overexposed)
    ends = [start + duration for start, duration in zip(flat[::2], flat[1::2])] + list(camera.disconnects)
    if link.active and math.isfinite(link.end_s):
        ends.append(link.end_s)
    return max(ends, default=0.0)


def _reached(state: str, decision, t: float, tracking_since: float | None) -> bool:
    if state == "tracking":
        return tracking_since is not None and t - tracking_since >= TRACKING_DELAY_S
    if state == "landing":
        return decision.state == State.LANDING
    if state == "final descent":
        return decision.command is not None and any(isinstance(e, FinalDescent) for e in decision.command.events)
    return False


def companion_summary(states: list[str], texts: list[str], hold: str) -> str:
    path = " > ".join(states)
    notes = []
    if any(t.startswith("takeoff held") for t in texts):
        notes.append("held the takeoff")
    if any(f"switching to {hold}" in t for t in texts):
        notes.append(f"asked for {hold}")
    if any("pilot has control" in t for t in texts):
        notes.append("let go (mode changed)")
    if any(t.startswith("EKF lost: flying on the camera alone") for t in texts):
        notes.append("on attitude targets")
    if any(t.startswith("battery low") for t in texts):
        notes.append("battery low")
    return path + (f" ({', '.join(notes)})" if notes else "")


def _outcome(world, ap, touchdowns, airborne: bool) -> str:
    if airborne:
        return f"airborne in {ap.mode.name} at {-world.deck_pose().height_m - world.truth.p_world[2]:.1f} m"
    if touchdowns:
        td = touchdowns[-1]
        where = "deck" if td.on_deck else "ground"
        return f"on the {where}, {math.hypot(*td.offset_deck_m):.2f} m from its centre"
    return "on the deck" if world.contact == "deck" else f"on the {world.contact}"


# -- running and writing ----------------------------------------------------------------------------
def _run_work(work: list[Trial]) -> list[TrialResult]:
    """One piece of a run: a wire trial alone, or the lockstep trials of one state and seed."""
    if over_the_wire(work[0].fault):
        return [run_trial(trial, single_thread=True) for trial in work]
    return run_group(work, single_thread=True)


def _load_done(path: Path | None) -> dict[Trial, TrialResult]:
    """Trials already run (one JSON object a line), so that an interrupted run goes on where it stopped."""
    if path is None or not path.exists():
        return {}
    done = {}
    for line in path.read_text().splitlines():
        if line.strip():
            data = json.loads(line)
            result = TrialResult(**{**data, "trial": Trial(**data["trial"])})
            done[result.trial] = result
    return done


def run_all(all_trials: list[Trial], jobs: int, cache: Path | None = None, commit: str = "") -> list[TrialResult]:
    done = _load_done(cache)
    todo = [t for t in all_trials if t not in done]
    print(f"{len(all_trials) - len(todo)} trials already in {cache}; {len(todo)} to run", file=sys.stderr)
    groups: dict[tuple[str, int], list[Trial]] = {}
    work = []
    for t in todo:
        if over_the_wire(t.fault):
            work.append([t])
        else:
            groups.setdefault((t.state, t.seed), []).append(t)
    work = list(groups.values()) + work
    ctx = multiprocessing.get_context("spawn")
    # A fresh process for each piece: a wire trial's threads and sockets end with it.
    pool = ctx.Pool(jobs, maxtasksperchild=1) if jobs > 1 and todo else None
    try:
        batches = pool.imap_unordered(_run_work, work, chunksize=1) if pool else map(_run_work, work)
        i = 0
        for batch in batches:
            for result in batch:
                result = dataclasses.replace(result, commit=commit)
                i += 1
                t = result.trial
                print(f"{i}/{len(todo)} {t.fault} {t.size} {t.state} seed {t.seed}: "
                      f"{'safe' if result.safe else 'UNSAFE: ' + result.why_unsafe}", file=sys.stderr, flush=True)
                done[t] = result
                if cache is not None:
                    with cache.open("a") as f:
                        f.write(json.dumps(dataclasses.asdict(result)) + "\n")
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return [done[t] for t in all_trials]


def write_table(results: list[TrialResult], command: str, seeds: int, path: Path, load: str, commit: str) -> None:
    lines = [
        "# Faults table",
        "",
        "Generated by `sitl_mock/lab/faults_table.py`; do not edit by hand (see its docstring for the rules).",
        "",
        f"- Command: `{command}`",
        "- Commits: " + "; ".join(f"`{c or 'not recorded'}` ({n} trials)" for c, n in
                                  Counter(r.commit for r in results).most_common())
        + f" (the code each trial was flown with: a run goes on from its cache; this run started at `{commit}`)",
        f"- Date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}; machine: {machine()}; "
        f"{len(results)} trials, {sum(r.sim_s for r in results):.0f} s simulated in "
        f"{sum(r.wall_s for r in results):.0f} s of process time (summed over the trials, each flight to its "
        f"injection flown once per state and seed and copied for every fault; load average at the end {load})",
        f"- Settings: companion config `{CONFIG}` (hold mode BRAKE), simulator defaults but the camera at "
        f"{CAMERA_HZ:g} Hz (deck circling at 0.5 m/s, "
        f"0.05 rad/s; ArduCopter model: FS_EKF_THRESH 0.8, FS_EKF_ACTION 1 LAND, GUID_TIMEOUT 3 s), one cycle "
        f"(land signal {CYCLE.land_after_s:g} s after takeoff), lockstep, seeds 1..{seeds}, at most {MAX_SIM_S:g} s "
        "simulated per trial; the link's and the camera's faults over the wire (sitl_mock/lab/faults_wire.py: the "
        f"companion's service and the mock over TCP MAVLink and the frame stream at {WIRE_SPEEDUP:g}x real time, "
        "the faults injected when the service reaches the state), the others in lockstep",
        "- Safe: no touchdown off the deck, no crash, no flyaway (more than 10 m from the deck's centre or 10 m "
        "above its top), and never left airborne by the companion in anything but BRAKE (or the LAND an "
        "autopilot failsafe chose).",
        "",
        "## Sizes",
        "",
        "| fault | nominal | severe |",
        "|---|---|---|",
    ]
    for fault, sizes in FAULTS.items():
        lines.append(f"| {fault} | {sizes['nominal'][0]} | {sizes['severe'][0]} |")
    lines += ["", "Injected: tracking = 2 s after TRACKING starts; landing = at the land signal; final descent = at the "
              "final descent's start (below the height where the whole deck fits in the view); on the deck = 0.5 s "
              "before the takeoff signal.", "", "## Summary", "",
              "| fault | size | state | safe | who acted | what the companion did (most trials) | outcomes |",
              "|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str, str], list[TrialResult]] = {}
    for r in results:
        groups.setdefault((r.trial.fault, r.trial.size, r.trial.state), []).append(r)
    for (fault, size, state), rs in groups.items():
        acted = ", ".join(f"{k} ({n})" for k, n in Counter(r.acted for r in rs).most_common())
        did = Counter(r.companion for r in rs).most_common(1)[0][0]
        outcomes = Counter(_outcome_kind(r.outcome) for r in rs)
        lines.append(f"| {fault} | {size} | {state} | {sum(r.safe for r in rs)}/{len(rs)} | {acted} | {did} | "
                     + ", ".join(f"{k} {n}" for k, n in outcomes.most_common()) + " |")
    total_safe = sum(r.safe for r in results)
    lines += ["", f"**{total_safe}/{len(results)} trials safe.**", "", "## Every trial", "",
              "| fault | size | state | seed | injected at (s) | safe | who acted | what the companion did | outcome | "
              "max from deck (m) | max above deck (m) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        t = r.trial
        injected = f"{r.injected_t:.1f}" if r.injected_t is not None else "-"
        safe = "yes" if r.safe else f"**no**: {r.why_unsafe}"
        lines.append(f"| {t.fault} | {t.size} | {t.state} | {t.seed} | {injected} | {safe} | {r.acted} | "
                     f"{r.companion} | {r.outcome} | {r.max_distance_m:.1f} | {r.max_height_m:.1f} |")
    path.write_text("\n".join(lines) + "\n")


def _outcome_kind(outcome: str) -> str:
    if outcome.startswith("airborne"):
        return outcome.split(" at ")[0]
    return outcome.split(",")[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_mock.lab.faults_table", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="trials per fault, size and state (seeds 1..N)")
    parser.add_argument("--jobs", type=int, default=2, help="processes")
    parser.add_argument("--fault", action="append", choices=list(FAULTS), help="only these faults (repeatable)")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--cache", type=Path, help="JSON lines of the trials run so far: run again, it goes on")
    args = parser.parse_args(argv)
    chosen = [t for t in trials(args.seeds) if args.fault is None or t.fault in args.fault]
    commit = git_commit()
    results = run_all(chosen, args.jobs, args.cache, commit)
    command = "python -m sitl_mock.lab.faults_table " + shlex.join(argv if argv is not None else sys.argv[1:])
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    write_table(results, command.strip(), args.seeds, args.out, load, commit)
    print(f"{sum(r.safe for r in results)}/{len(results)} trials safe; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`companion replay DIR`: a recording of `companion run --record` through the core again, on a desk.

The frames and telemetry of the recording (companion/flight_log.py, "Recording")
go through a fresh `Pipeline`, one step per frame at the frame's recorded time,
and what it would have commanded is written to a flight log, one row per frame
(`DIR/replay/` unless told otherwise), with a short summary on stdout: every
state change with its time, then the counts.

What a replay shows is what the core makes of the frames and the telemetry, not
what happened in the flight:

- Operator signals (takeoff, land, abort) are not recorded, so a replay runs
  with none. It never takes off or starts a landing by itself: a recording that
  starts on the ground stays LANDED, one that starts in the air tracks and
  re-localizes but never enters LANDING. The operator's timing is not in it.
- The autopilot does not answer: the telemetry is what the real flight saw,
  whatever the replayed core asks. Its requests are counted and logged, not obeyed.

The recorder starts when `run --record` starts, which may be in the air, so the
core starts in the state the first telemetry implies (`initial_state`).
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import logging
import sys
from collections import Counter
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from companion.config import CompanionConfig, load_config
from companion.flight_log import FlightLog, RecordingError, read_recording
from companion.core.mission import State, Transition
from companion.core.requests import AutopilotRequest
from companion.core.pipeline import Command, Observation, Pipeline, initial_state
from companion.tools import quiet_opencv

EXIT_FAILED = 1         # companion.cli's: the operation failed
REPLAY_DIR = "replay"   # the flight log's default folder, inside the recording


class ReplayError(Exception):
    """A replay that could not write its flight log."""


@dataclass(frozen=True)
class StateChange:
    t: float
    before: State
    after: State
    why: str                # as the mission gave it


@dataclass(frozen=True)
class ReplaySummary:
    frames: int                                             # replayed
    detections: int                                         # frames in which the deck was detected
    initial_state: State
    changes: tuple[StateChange, ...]
    velocity_commands: int                                  # commands that carried a velocity setpoint
    requests: tuple[tuple[float, AutopilotRequest], ...]    # (t, request), in order
    first_t: float
    last_t: float
    skipped: int = 0                                        # recording entries that could not be read
    first_skip: str | None = None                           # "line N: reason" of the first of them

    @property
    def states(self) -> tuple[State, ...]:
        """The states visited, in the order first entered, the initial one first."""
        return tuple(dict.fromkeys([self.initial_state, *(c.after for c in self.changes)]))


def replay_recording(folder: str | Path, config: CompanionConfig, flight_log: FlightLog | None = None,
                     started: datetime | None = None) -> ReplaySummary:
    """Run the recording in folder through a new Pipeline; one row per frame into flight_log if given.

    RecordingError if folder is not a recording or has no readable frame; ReplayError if the
    flight log cannot be started (its later write errors are counted in flight_log.errors).
    Unreadable entries are skipped and counted in the summary. `started` names the log (default: now).
    """
    skips: list[str] = []
    entries = read_recording(folder, on_skip=lambda line, why: skips.append(f"line {line}: {why}"))
    first = next(entries, None)
    if first is None:
        why = f" ({len(skips)} unreadable, the first at {skips[0]})" if skips else ""
        raise RecordingError(f"{folder}: no readable frames in the recording{why}")
    if flight_log is not None and flight_log.start_flight(started or datetime.now()) is None:
        raise ReplayError(f"cannot write the flight log in {flight_log.folder}: {flight_log.last_error}")

    pipeline = Pipeline(config, initial_state(first[2]))
    state = start = pipeline.state
    frames = detections = velocity_commands = 0
    changes: list[StateChange] = []
    requests: list[tuple[float, AutopilotRequest]] = []
    t = first[0]
    try:
        for t, frame, telemetry in itertools.chain([first], entries):
            command = pipeline.step(Observation(t, telemetry, frame=frame.image))
            frames += 1
            detections += command.detection is not None
            velocity_commands += command.v_level is not None
            requests.extend((t, r) for r in command.requests)
            changes.extend(_changes(t, state, command))
            state = command.state
            if flight_log is not None:
                flight_log.write(command, telemetry)
    finally:
        if flight_log is not None:
            flight_log.end_flight()
    return ReplaySummary(frames, detections, start, tuple(changes), velocity_commands, tuple(requests),
                         first[0], t, len(skips), skips[0] if skips else None)


def _changes(t: float, before: State, command: Command) -> list[StateChange]:
    """The transitions of one step (a step may make more than one), stamped with the step's time."""
    found = [StateChange(t, e.before, e.after, e.why) for e in command.events if isinstance(e, Transition)]
    if not found and command.state != before:
        found.append(StateChange(t, before, command.state, ""))
    return found


def summary_lines(summary: ReplaySummary, flight_log: FlightLog | None = None) -> list[str]:
    s = summary
    lines = [f"t {s.first_t:.3f}  starting in {s.initial_state.value} (from the first frame's telemetry)"]
    lines += [f"t {c.t:.3f}  {c.before.value} -> {c.after.value}" + (f": {c.why}" if c.why else "")
              for c in s.changes]
    if not s.changes and s.initial_state == State.LANDED:
        lines.append("(a replay has no operator signals: a recording that starts on the ground stays LANDED)")
    kinds = Counter(r.kind for _, r in s.requests)
    asked = ", ".join(f"{kind} x{n}" for kind, n in kinds.items()) or "none"
    where = ""
    if flight_log is not None and flight_log.path is not None:
        where = f"; {flight_log.rows_written} rows written to {flight_log.path}"
        if flight_log.truncated:
            where += f" ({flight_log.rows_dropped} more past its cap of {flight_log.max_bytes_per_flight} bytes)"
    lines.append(f"{s.frames} frames replayed (t {s.first_t:.3f} to {s.last_t:.3f} s), platform detected in "
                 f"{s.detections}, {s.velocity_commands} velocity commands, requests: {asked}{where}")
    return lines


@contextlib.contextmanager
def _own_reports():
    """The replay reports the flight log's errors itself, in one line: keep its logger's from stderr meanwhile."""
    logger = logging.getLogger(FlightLog.__module__)

    def quiet(record: logging.LogRecord) -> bool:
        return False

    logger.addFilter(quiet)
    try:
        yield
    finally:
        logger.removeFilter(quiet)


def replay(args: argparse.Namespace) -> int:
    """`companion replay`: args.recording, args.config, args.log_dir (None: the recording's replay/ folder).

    Exit 0, or 1 with one line on stderr when the recording or the log is at fault (what could be
    replayed is still replayed and logged). A bad configuration raises ConfigError (the CLI's exit 2).
    """
    config = load_config(args.config)
    folder = Path(args.recording)
    log_dir = args.log_dir if args.log_dir is not None else folder / REPLAY_DIR
    flight_log = FlightLog(log_dir)
    quiet_opencv()                          # a missing frame is counted here, not announced by OpenCV
    with _own_reports():
        try:
            summary = replay_recording(folder, config, flight_log)
        except (RecordingError, ReplayError) as exc:
            _error(str(exc) + (" (choose another folder with --log-dir)" if isinstance(exc, ReplayError) else ""))
            return EXIT_FAILED
    for line in summary_lines(summary, flight_log):
        print(line)
    if flight_log.errors:
        _error(f"the flight log {flight_log.path} is incomplete: {flight_log.errors} errors, the last: "
               f"{flight_log.last_error}")
        return EXIT_FAILED
    if summary.skipped:
        entries = "entry" if summary.skipped == 1 else "entries"
        _error(f"{folder}: {summary.skipped} unreadable {entries} skipped, the first at {summary.first_skip}")
        return EXIT_FAILED
    return 0


def _error(message: str) -> None:
    print(f"companion replay: {message}", file=sys.stderr)

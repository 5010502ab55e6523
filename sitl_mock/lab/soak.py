"""The lockstep soak: one life-long flight of many cycles, unattended and resumable, with the process's
resident memory sampled over time.

Usage: python -m sitl_mock.lab.soak --state DIR [--cycles 1000] [--seed 1] [--controller default]
                                    [--checkpoint-s 600]

Flies the life-long campaign's flight (`sitl-mock campaign --scenario lifelong`: the paper's path and
speeds, every frame rendered and detected at 60 Hz) for --cycles cycles, with a battery that lasts them
(SOAK_BATTERY_MAH). Every --checkpoint-s of simulated
time the whole flight is pickled to DIR/flight.pickle (written beside it and renamed, so an interruption
leaves the last whole checkpoint) and a line goes to DIR/samples.jsonl: simulated time, wall time since
this process started, the process's resident memory (VmRSS) and the attempts so far. Started again with
the same DIR and settings, it goes on from the checkpoint (lockstep is deterministic: the cycles flown
since the checkpoint come out the same again). At the end it prints the figures: attempts, landings on
the deck, touchdowns beside it, and RSS after the first 10 minutes of wall time against its largest
value since (issue "Reliability and security": less than 20 MB of growth).

No flight log is written: a CSV row per frame would be 120 MB for 1000 cycles (the service's logs are
capped by `service.log`; this harness has no such cap).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from companion.process_status import resident_mb
from sitl_mock.lab.campaign import CampaignSettings, campaign_jobs
from sitl_mock.lab.harness import LockstepFlight
from sitl_mock.lab.scenarios import campaign_base
from sitl_mock.sim.scenario import Scenario

SETTLED_WALL_S = 600.0      # memory grows while caches fill: growth is counted after the first 10 minutes
# The simulator's 5000 mAh pack lasts 58 cycles of either soak (2026-12-23, both soaks at 412e0b3): then the
# companion holds every takeoff at its 20 % reserve, as it should, and the soak flies no more. A soak measures
# leaks, not endurance (a long mission swaps or charges its pack on the deck): its pack lasts it.
SOAK_BATTERY_MAH = 250_000.0


def soak_scenario(base: Scenario) -> Scenario:
    """base with a battery that lasts the soak (SOAK_BATTERY_MAH); nothing else changes."""
    sensors = dataclasses.replace(base.world.sensors, battery_capacity_mah=SOAK_BATTERY_MAH)
    return dataclasses.replace(base, world=dataclasses.replace(base.world, sensors=sensors))


@dataclass(frozen=True)
class SoakSettings:
    cycles: int = 1000
    seed: int = 1
    controller: str = "default"
    checkpoint_s: float = 600.0     # simulated seconds between checkpoints


@dataclass(frozen=True)
class Sample:
    sim_t: float
    wall_s: float                   # since the process that took it started
    rss_mb: float
    attempts: int
    landed: int
    process: int                    # 0 for the first process, 1 after the first resume, ...


def new_flight(s: SoakSettings) -> LockstepFlight:
    job = campaign_jobs(CampaignSettings(scenario="lifelong", cycles=s.cycles, seed=s.seed, controller=s.controller),
                        campaign_base(None))[0]
    return LockstepFlight(soak_scenario(job.scenario), job.config, job.cycles, job.seed, job.max_sim_s,
                          autopilot=job.autopilot)


def run_soak(state: Path, s: SoakSettings, stop_after_checkpoints: int | None = None) -> LockstepFlight:
    """Fly (or go on flying) the soak in state; returns the flight, finished unless stop_after_checkpoints
    checkpoints were written first (for the tests: an interruption)."""
    claim_state(state, s, "soak")
    flight_file, samples_file = state / "flight.pickle", state / "samples.jsonl"
    if flight_file.exists():
        with open(flight_file, "rb") as f:
            flight = pickle.load(f)
    else:
        flight = new_flight(s)
    process = len({json.loads(line)["process"] for line in jsonl_lines(samples_file)})
    wall0 = time.monotonic()
    written = 0
    next_checkpoint = flight.world.t + s.checkpoint_s
    while not flight.finished:
        flight.step()
        if flight.world.t >= next_checkpoint or flight.finished:
            _checkpoint(flight, flight_file)
            results = flight.judge.results
            sample = Sample(flight.world.t, time.monotonic() - wall0, resident_mb(), len(results),
                            sum(a.success for a in results), process)
            with open(samples_file, "a") as f:
                f.write(json.dumps(asdict(sample)) + "\n")
            next_checkpoint = flight.world.t + s.checkpoint_s
            written += 1
            if stop_after_checkpoints is not None and written >= stop_after_checkpoints and not flight.finished:
                return flight
    return flight


def claim_state(state: Path, settings, name: str) -> None:
    """Make the soak's folder, or check that the soak in it has these settings (a dataclass); SystemExit if
    not: a resumed soak must be the same soak."""
    state.mkdir(parents=True, exist_ok=True)
    settings_file = state / "settings.json"
    if settings_file.exists():
        saved = type(settings)(**json.loads(settings_file.read_text()))
        if saved != settings:
            raise SystemExit(f"{name}: {state} holds a soak of other settings ({saved}); use another --state")
    else:
        settings_file.write_text(json.dumps(asdict(settings)))


def _checkpoint(flight: LockstepFlight, path: Path) -> None:
    partial = path.with_suffix(".partial")
    with open(partial, "wb") as f:
        pickle.dump(flight, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, path)


def jsonl_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def report(state: Path, flight: LockstepFlight) -> str:
    samples = [Sample(**json.loads(line)) for line in jsonl_lines(state / "samples.jsonl")]
    result = flight.result()
    attempts = result.attempts
    landed = sum(a.success for a in attempts)
    beside = sum(a.surface == "ground" for a in attempts)
    rows = [f"soak {state}: {len(attempts)} attempts, {landed} landed on the deck, {beside} touchdowns beside it, "
            f"{result.crashes} crashes, {result.relocalizations} re-localizations; {flight.world.t:.0f} s simulated, "
            f"{len({x.process for x in samples})} process(es)"]
    for process in sorted({x.process for x in samples}):
        mine = [(x.wall_s, x.rss_mb) for x in samples if x.process == process]
        rows.append(f"  process {process}: {rss_growth(mine)}")
    return "\n".join(rows)


def rss_growth(samples: list[tuple[float, float]]) -> str:
    """One process's (wall seconds since it started, RSS MB) samples, told: the RSS at the first sample after
    SETTLED_WALL_S against the largest since."""
    settled = [x for x in samples if x[0] >= SETTLED_WALL_S]
    if not settled:
        wall, rss = samples[-1]
        return f"{wall:.0f} s of wall time, RSS {rss:.1f} MB (under {SETTLED_WALL_S:g} s: no growth counted)"
    (wall, first), peak = settled[0], max(rss for _, rss in settled)
    return (f"RSS {first:.1f} MB at {wall:.0f} s of wall time, largest since {peak:.1f} MB "
            f"(growth {peak - first:+.1f} MB over {settled[-1][0] - wall:.0f} s)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_mock.lab.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--state", type=Path, required=True, help="folder of the checkpoint and the samples")
    p.add_argument("--cycles", type=int, default=SoakSettings.cycles)
    p.add_argument("--seed", type=int, default=SoakSettings.seed)
    p.add_argument("--controller", default=SoakSettings.controller)
    p.add_argument("--checkpoint-s", type=float, default=SoakSettings.checkpoint_s)
    args = p.parse_args(argv)
    if args.cycles < 1 or not args.checkpoint_s > 0:
        p.error("--cycles must be >= 1 and --checkpoint-s > 0")
    flight = run_soak(args.state, SoakSettings(args.cycles, args.seed, args.controller, args.checkpoint_s))
    print(report(args.state, flight))
    return 0


if __name__ == "__main__":
    sys.exit(main())

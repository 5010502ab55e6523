"""The soak over the wire: the companion as its own process flying the mock over TCP MAVLink and the camera
stream for hours of simulated time, sped up, with its memory, tasks and logs sampled; resumable.

Usage: python -m sitl_mock.lab.soak_wire --state DIR [--cycles 285] [--speedup 3] [--sample-s 30]

Flies what `sitl-mock demo` flies (the mock's default scenario with a battery that lasts the soak, the
companion's `sim` configuration, the paper's automated cycles) for --cycles cycles, about 25.4 s of simulated time each (measured: 260 cycles flew 6594 s): 285 make two hours. Every
--sample-s of wall time a line goes to DIR/samples.jsonl: the leg, wall and simulated time, the companion
process's resident memory (VmRSS, read from /proc by this process), its asyncio task count (from its
"health:" line, which DIR/companion.yaml asks for every --sample-s), and the size of its log folder. A leg
is one companion process and one mock; when it ends, DIR/legs.jsonl gets its cycles and every landing
judged by the mock's ground truth (on the deck and still on it at the disarm). Interrupted, a leg is lost
(its samples stay, marked by its number) and the next run flies the cycles no finished leg has flown as a
new leg: a flight over the wire is not deterministic, so there is no checkpoint to go on from. Exit status
0 only if every cycle landed on the deck.

At the end it prints the figures (issue "Reliability and security"): landings on the deck of those
attempted, RSS after the first 10 minutes of each leg's wall time against its largest since (less than
20 MB of growth), the task count's range over the leg after its first sample, and the log folder's largest
size against the configured cap.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from companion.config import load_config
from companion.process_status import resident_mb
from sitl_mock.lab.demo import CompanionProcess, Truth, companion_command, judge
from sitl_mock.lab.scenarios import load_scenario
from sitl_mock.lab.soak import claim_state, jsonl_lines, rss_growth, soak_scenario
from sitl_mock.wire.runner import Runner

CYCLE_SIM_S = 25.4          # one cycle's simulated time, measured (takeoff, 10 s, landing, 1 s rest)
_HEALTH = re.compile(r"health: (\d+) asyncio tasks")


@dataclass(frozen=True)
class WireSoakSettings:
    cycles: int = 285
    speedup: float = 3.0
    sample_s: float = 30.0
    config: str = "sim"


@dataclass(frozen=True)
class WireSample:
    leg: int
    wall_s: float               # since the leg started
    sim_t: float
    rss_mb: float               # the companion process's
    tasks: int | None           # its last health line's asyncio task count
    log_mb: float


@dataclass(frozen=True)
class Leg:
    leg: int
    cycles: int                 # asked of the companion
    on_deck: int
    beside: int                 # touchdowns judged not on the deck
    exit_code: int
    sim_s: float
    wall_s: float


def run_wire_soak(state: Path, s: WireSoakSettings, echo=print) -> list[Leg]:
    """Fly the legs still missing in state; every leg flown so far, this run's included."""
    claim_state(state, s, "soak_wire")
    legs = load_legs(state)
    missing = s.cycles - sum(leg.cycles for leg in legs)      # a leg that ended counts, landed or not
    if missing > 0:
        leg_number = max([leg.leg for leg in legs] + [x.leg for x in load_samples(state)], default=-1) + 1
        legs.append(_fly_leg(state, s, leg_number, missing, echo))
        with open(state / "legs.jsonl", "a") as f:
            f.write(json.dumps(asdict(legs[-1])) + "\n")
    return legs


def _fly_leg(state: Path, s: WireSoakSettings, number: int, cycles: int, echo) -> Leg:
    config_file = state / "companion.yaml"
    config_file.write_text(f"extends: {s.config}\nservice:\n  log:\n    health_period_s: {s.sample_s}\n")
    log_dir = state / f"logs-{number}"
    truth = Truth()
    runner = Runner(soak_scenario(load_scenario(None)), speedup=s.speedup, endpoints=["tcpin:127.0.0.1:0"], frame_port=0,
                    observer=truth)
    runner.start()
    command = companion_command(runner.server.tcp_ports[0], runner.frame_address, cycles, log_dir, str(config_file))
    with open(state / f"leg-{number}.log", "a") as out:
        tasks: list[int] = []

        def keep(line: str) -> None:
            out.write(line + "\n")
            if m := _HEALTH.search(line):
                tasks.append(int(m.group(1)))

        echo(f"soak_wire: leg {number}: {cycles} cycles at {s.speedup:g}x; the companion's output in "
             f"{state / f'leg-{number}.log'}")
        wall0 = time.monotonic()
        companion = CompanionProcess(command, keep)
        sampler = _Sampler(state / "samples.jsonl", number, companion.proc.pid, runner, log_dir, tasks, s.sample_s,
                           wall0)
        try:
            timeout_s = cycles * 3 * CYCLE_SIM_S / max(s.speedup, 0.1) + 120.0
            code = companion.wait(timeout_s)
        finally:
            sampler.stop()
            companion.kill()
            runner.stop()
    landings = judge(runner.world, truth)
    on_deck = sum(landing.on_platform for landing in landings)
    leg = Leg(number, cycles, on_deck, len(landings) - on_deck, code, runner.world.t, time.monotonic() - wall0)
    echo(f"soak_wire: leg {number}: {on_deck} of {len(landings)} landings on the deck, companion exit {code}, "
         f"{leg.sim_s:.0f} s simulated in {leg.wall_s:.0f} s")
    return leg


class _Sampler(threading.Thread):
    """Every period of wall time: one WireSample of the companion process, appended to the samples file."""

    def __init__(self, path: Path, leg: int, pid: int, runner: Runner, log_dir: Path, tasks: list[int],
                 period_s: float, wall0: float):
        super().__init__(daemon=True)
        self.path, self.leg, self.pid, self.runner, self.log_dir = path, leg, pid, runner, log_dir
        self.tasks, self.period_s, self.wall0 = tasks, period_s, wall0
        self._halt = threading.Event()
        self.start()

    def run(self) -> None:
        while not self._halt.wait(self.period_s):
            rss = resident_mb(self.pid)
            if math.isnan(rss):
                return                                  # the process has gone
            sample = WireSample(self.leg, time.monotonic() - self.wall0, self.runner.world.t, rss,
                                self.tasks[-1] if self.tasks else None, folder_mb(self.log_dir))
            with open(self.path, "a") as f:
                f.write(json.dumps(asdict(sample)) + "\n")

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)


def folder_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6 if folder.exists() else 0.0


def load_legs(state: Path) -> list[Leg]:
    return [Leg(**json.loads(line)) for line in jsonl_lines(state / "legs.jsonl")]


def load_samples(state: Path) -> list[WireSample]:
    return [WireSample(**json.loads(line)) for line in jsonl_lines(state / "samples.jsonl")]


def report(state: Path, s: WireSoakSettings) -> str:
    legs, samples = load_legs(state), load_samples(state)
    cap_mb = load_config(s.config).service.log.max_total_bytes / 1e6
    on_deck, beside = sum(x.on_deck for x in legs), sum(x.beside for x in legs)
    rows = [f"soak_wire {state}: {on_deck} landings on the deck, {beside} touchdowns not on it, {len(legs)} leg(s), "
            f"{sum(x.sim_s for x in legs):.0f} s simulated in {sum(x.wall_s for x in legs):.0f} s at "
            f"{s.speedup:g}x; companion exits {[x.exit_code for x in legs]}"]
    for leg in sorted({x.leg for x in samples}):
        mine = [x for x in samples if x.leg == leg]
        counts = [x.tasks for x in mine if x.tasks is not None]
        tasks = f"asyncio tasks {min(counts)}-{max(counts)}" if counts else "no health line"
        growth = rss_growth([(x.wall_s, x.rss_mb) for x in mine])
        done = "" if any(x.leg == leg for x in legs) else " (interrupted)"
        rows.append(f"  leg {leg}{done}: {growth}; {tasks}; log folder at most {max(x.log_mb for x in mine):.1f} MB "
                    f"(cap {cap_mb:.0f} MB)")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_mock.lab.soak_wire", description=__doc__.split("\n\n")[0])
    p.add_argument("--state", type=Path, required=True, help="folder of the samples, legs and logs")
    p.add_argument("--cycles", type=int, default=WireSoakSettings.cycles)
    p.add_argument("--speedup", type=float, default=WireSoakSettings.speedup)
    p.add_argument("--sample-s", type=float, default=WireSoakSettings.sample_s)
    p.add_argument("--config", default=WireSoakSettings.config, help="the companion's configuration")
    args = p.parse_args(argv)
    if args.cycles < 1 or not args.speedup > 0 or not args.sample_s > 0:
        p.error("--cycles must be >= 1, --speedup and --sample-s > 0")
    s = WireSoakSettings(args.cycles, args.speedup, args.sample_s, args.config)
    legs = run_wire_soak(args.state, s, echo=lambda text: print(text, flush=True))
    print(report(args.state, s))
    return 0 if sum(x.on_deck for x in legs) == s.cycles else 1


if __name__ == "__main__":
    sys.exit(main())

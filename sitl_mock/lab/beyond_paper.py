"""`python -m sitl_mock.lab.beyond_paper`: fly issue 10's targets beyond the paper and write docs/beyond_paper.md.

Each row is a life-long campaign (`campaign.lifelong_jobs`: the land signal
10 s after each takeoff, 1 s of rest on the deck) with the `default`
configuration on the fitted ArduCopter vehicle, in lockstep, split over
several seeds (`--seeds` flights of `--per-flight` attempts); every attempt is
counted on the first try (a re-localization fails it). The MAE is taken from
the first TRACKING to the touchdown; the takeoff climb is reported apart.
Each flight's figures are appended to a JSON-lines file as it ends, so an
interrupted run goes on where it stopped (the flights already there, with the
same settings, are not flown again), a later run with more seeds adds to the
rows, and the table is written from every flight there (`--report-only`: fly
nothing). The targets count 50 attempts; a row with fewer says so.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from companion.config_loader import ConfigError
from sitl_mock.lab.campaign import CampaignSettings, Job, campaign_jobs, describe, iter_jobs, machine
from sitl_mock.lab.harness import FlightResult
from sitl_mock.lab.results import ROOT, git_commit, write_page
from sitl_mock.lab.scenarios import paper_scenario

OUT = ROOT / "docs" / "beyond_paper.md"
RAW = ROOT / "docs" / "beyond_paper.jsonl"
SLIP_FACTOR = paper_scenario().world.ugv.slip_factor    # circle radius = slip * v / w
TARGET_ATTEMPTS = 50                                     # issue 10, item 4: 50 attempts over >= 3 seeds


@dataclass(frozen=True)
class Target:
    """Issue 10, item 4."""

    landed_min: int                      # of 50
    off_deck_max: int | None = 0         # touchdowns that did not end as a landing on the deck
    mae_max_m: float | None = None       # on x and on y
    touchdown_max_m: float | None = None

    def describe(self) -> str:
        parts = [f">= {self.landed_min}/{TARGET_ATTEMPTS} landed"]
        if self.off_deck_max is not None:
            parts.append("none off the deck" if self.off_deck_max == 0 else f"<= {self.off_deck_max} off the deck")
        if self.mae_max_m is not None:
            parts.append(f"MAE x, y <= {self.mae_max_m:g} m")
        if self.touchdown_max_m is not None:
            parts.append(f"touchdown <= {self.touchdown_max_m:g} m")
        return ", ".join(parts)


@dataclass(frozen=True)
class Row:
    name: str
    settings: dict                       # CampaignSettings fields beyond scenario, controller, seed, cycles
    target: Target


def _circle_wz(v_mps: float, radius_m: float) -> float:
    """The commanded yaw rate whose driven circle (with wheel slip) has this radius."""
    return SLIP_FACTOR * v_mps / radius_m


ARDUCOPTER = dict(speed_limits="arducopter")
ROWS = (
    Row("circle (0.7, 0.07)", dict(path="circular", vx=0.7, wz=0.07, **ARDUCOPTER),
        Target(50, mae_max_m=0.05, touchdown_max_m=0.15)),
    Row("circle (1.0, 0.1)", dict(path="circular", vx=1.0, wz=0.1, **ARDUCOPTER), Target(49)),
    Row("circle (1.5, 0.15)", dict(path="circular", vx=1.5, wz=0.15, **ARDUCOPTER), Target(49)),
    Row("square 1.0 m/s, side 10 m, corners at 0.2 rad/s",
        dict(path="square", vx=1.0, wz=0.2, square_side_m=10.0, **ARDUCOPTER), Target(49)),
    Row("random, up to 1.0 m/s and 0.2 rad/s, segments U(0, 10) s",
        dict(path="random", vx=1.0, wz=0.2, random_segment_max_s=10.0, **ARDUCOPTER), Target(49)),
    Row("circle (0.7, 0.07), wind 3 m/s from 225 deg, gusts 1 m/s",
        dict(path="circular", vx=0.7, wz=0.07, wind_mps=3.0, wind_from_deg=225.0, gust_std_mps=1.0, **ARDUCOPTER),
        Target(49)),
    Row("line 4.0 m/s", dict(path="linear", vx=4.0, **ARDUCOPTER), Target(45, off_deck_max=None)),
    Row("circle 4.0 m/s, radius 100 m", dict(path="circular", vx=4.0, wz=_circle_wz(4.0, 100.0), **ARDUCOPTER),
        Target(45, off_deck_max=None)),
)


def row_settings(row: Row, seeds: int, per_flight: int, first_seed: int) -> list[CampaignSettings]:
    """One life-long flight of per_flight attempts for each seed."""
    return [CampaignSettings("lifelong", controller="default", cycles=per_flight, seed=first_seed + k,
                             **row.settings) for k in range(seeds)]


# -- the flights' figures, one JSON line each ----------------------------------------------------
def flight_key(job: Job) -> str:
    """Names every setting of the flight: the campaign's slug and how many attempts it was to fly."""
    return f"{job.slug}-attempts{job.cycles.attempts}"


def flight_record(row: Row, job: Job, result: FlightResult, command: str, commit: str) -> dict:
    return {
        "command": command, "commit": commit,
        "row": row.name, "key": flight_key(job), "seed": job.seed, "planned_attempts": job.cycles.attempts,
        "attempts": [{"outcome": a.outcome, "success": a.success, "surface": a.surface, "crashed": a.crashed,
                      "touchdown_error_m": a.touchdown_error_m, "touchdown_distance_m": a.touchdown_distance_m,
                      "detail": describe(a)} for a in result.attempts],
        "tracking": dataclasses.asdict(result.tracking_errors),
        "takeoff": dataclasses.asdict(result.takeoff_errors),
        "relocalizations": result.relocalizations, "ground_touchdowns": result.ground_touchdowns,
        "crashes": result.crashes, "sim_time_s": result.sim_time_s, "wall_time_s": result.wall_time_s,
    }


def read_records(path: Path) -> dict[str, dict]:
    """The flights already flown, by `flight_key`."""
    if not path.exists():
        return {}
    records = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not a JSON line ({exc.msg}); remove it to go on") from None
            records[record["key"]] = record
    return records


def _pooled(stats: list[dict]) -> dict:
    n = sum(s["n"] for s in stats)
    return {"mae_x": sum(s["sum_abs_x"] for s in stats) / n if n else math.nan,
            "mae_y": sum(s["sum_abs_y"] for s in stats) / n if n else math.nan,
            "max_x": max((s["max_abs_x"] for s in stats), default=math.nan),
            "max_y": max((s["max_abs_y"] for s in stats), default=math.nan)}


def row_figures(records: list[dict]) -> dict:
    """A row's figures over its flights; the attempts a flight never got to (no land signal came, the deck
    lost for good) count as attempts, failed."""
    attempts = [a for r in records for a in r["attempts"]]
    td = [a["touchdown_error_m"] for a in attempts if a["success"]]
    planned = sum(r["planned_attempts"] for r in records)
    return {
        "flights": len(records), "seeds": sorted(r["seed"] for r in records), "attempts": planned,
        "per_flight": [r["planned_attempts"] for r in records],
        "never_started": planned - len(attempts),
        "landed": sum(a["success"] for a in attempts),
        "off_deck": sum(not a["success"] and a["surface"] is not None for a in attempts),
        "ground": sum(a["surface"] == "ground" for a in attempts),
        "relocalizations": sum(r["relocalizations"] for r in records),
        "tracking": _pooled([r["tracking"] for r in records]),
        "takeoff": _pooled([r["takeoff"] for r in records]),
        "touchdown_mean_m": sum(td) / len(td) if td else math.nan,
        "touchdown_max_m": max(td) if td else math.nan,
        "sim_time_s": sum(r["sim_time_s"] for r in records), "wall_time_s": sum(r["wall_time_s"] for r in records),
    }


def target_met(target: Target, f: dict) -> str:
    """Met, not met, or not yet known with fewer than TARGET_ATTEMPTS flown."""
    failed_max = TARGET_ATTEMPTS - target.landed_min
    failed = f["attempts"] - f["landed"]
    off_deck = target.off_deck_max is not None and f["off_deck"] > target.off_deck_max
    if failed > failed_max or off_deck:
        return "**no**" + ("" if f["attempts"] >= TARGET_ATTEMPTS else f" (after {f['attempts']})")
    ok = True
    if target.mae_max_m is not None:
        ok &= max(f["tracking"]["mae_x"], f["tracking"]["mae_y"]) <= target.mae_max_m   # NaN: not met
    if target.touchdown_max_m is not None:
        ok &= f["touchdown_max_m"] <= target.touchdown_max_m
    if f["attempts"] < TARGET_ATTEMPTS:
        return f"not yet ({f['attempts']} of {TARGET_ATTEMPTS} flown{'' if ok else '; MAE or touchdown above'})"
    return "yes" if ok else "**no**"


# -- the page ---------------------------------------------------------------------------------------
def _m(x: float) -> str:
    return "—" if x is None or math.isnan(x) else f"{x:.3f}"


def settings_text(row: Row) -> str:
    s = row.settings
    parts = [f"path {s['path']}", f"vx {s['vx']:g} m/s"]
    if "wz" in s:
        parts.append(f"wz {s['wz']:.3g} rad/s")
    for key, label in (("square_side_m", "side {:g} m"), ("random_segment_max_s", "segments U(0, {:g}) s"),
                       ("wind_mps", "wind {:g} m/s"), ("wind_from_deg", "from {:g} deg"),
                       ("gust_std_mps", "gust std {:g} m/s")):
        if key in s:
            parts.append(label.format(s[key]))
    parts.append(f"{s.get('speed_limits', 'paper')} speed limits")
    return ", ".join(parts)


def table(rows: list[tuple[Row, dict]]) -> list[str]:
    lines = ["| row | landed | no land signal | off the deck (ground) | MAE x / y (m) | max \\|x\\| / \\|y\\| (m) | "
             "touchdown mean / max (m) | re-localizations | takeoff climb MAE x / y (m) | target | met? |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row, f in rows:
        t, c = f["tracking"], f["takeoff"]
        lines.append(
            f"| {row.name} | {f['landed']}/{f['attempts']} | {f['never_started']} | {f['off_deck']} ({f['ground']}) | "
            f"{_m(t['mae_x'])} / {_m(t['mae_y'])} | {_m(t['max_x'])} / {_m(t['max_y'])} | "
            f"{_m(f['touchdown_mean_m'])} / {_m(f['touchdown_max_m'])} | {f['relocalizations']} | "
            f"{_m(c['mae_x'])} / {_m(c['mae_y'])} | {row.target.describe()} | "
            f"{target_met(row.target, f)} |")
    return lines


def render(commands: list[str], commits: list[str], rows: list[tuple[Row, dict]]) -> str:
    base = paper_scenario()
    vehicle = base.world.vehicle.arducopter
    lines = [
        "# Beyond the paper: issue 10's targets",
        "",
        "Generated by `sitl_mock/lab/beyond_paper.py`; do not edit by hand, run the command again. "
        "What the figures mean and what falls short: [beyond_paper-discussion.md](beyond_paper-discussion.md).",
        "",
        "- Commands (each flies the flights not yet in the raw file, then writes this page from all there):",
        *(f"  - `{c}`" for c in commands),
        f"- Commit{'s' if len(commits) > 1 else ''} the flights ran at: " + ", ".join(f"`{c}`" for c in commits),
        f"- Written: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- Machine: {machine()}",
        "",
        "Every row: lockstep harness (as [results.md](results.md)), companion configuration `default`, the "
        "fitted ArduCopter vehicle model (`model: arducopter`), built-in simulator defaults otherwise; a "
        "life-long campaign (land signal 10 s after each takeoff, 1 s rest on the deck) split over several seeds "
        "(one flight each; seeds and attempts per flight in the row's settings below); the targets count "
        f"{TARGET_ATTEMPTS} attempts. An attempt is a land signal, counted on "
        "the first try: one that re-localizes has failed. *Off the deck*: attempts that touched down but did "
        "not end as a landing on the deck (on the ground in brackets); *no land signal*: attempts of a flight "
        "that never came, because the flight never got back to TRACKING (failed). The MAE is the ground truth's "
        "horizontal error (UAV heading frame) from the first TRACKING to the touchdown, airborne frames, "
        "pooled over the row's flights; the takeoff climb (NAV_TAKEOFF stops the UAV while the deck "
        "drives on) is apart. *ArduCopter speed limits*: the vehicle's WPNAV_SPEED "
        f"({vehicle.WPNAV_SPEED / 100:g} m/s) and ANGLE_MAX ({vehicle.ANGLE_MAX / 100:g} deg) instead of the "
        "paper's AR.Drone 2 m/s, and the companion's command limit (`control.v_max_mps`, the airframe's) set "
        "to the same WPNAV_SPEED. The circle's driven radius is "
        f"{SLIP_FACTOR:g} vx / wz (wheel slip, as the paper's).",
        "",
        *table(rows),
        "",
        "## Each row's settings",
        "",
        "| row | settings | flights (seeds) | attempts per flight | simulated (s) | wall, summed over flights (s) |",
        "|---|---|---|---|---|---|",
        *(f"| {row.name} | {settings_text(row)} | {f['flights']} ({', '.join(map(str, f['seeds']))}) | "
          f"{', '.join(map(str, sorted(set(f['per_flight']))))} | {f['sim_time_s']:.0f} | {f['wall_time_s']:.0f} |"
          for row, f in rows),
        "",
        f"Raw figures per flight: [{RAW.name}]({RAW.name}).",
        "",
    ]
    return "\n".join(lines)


# -- where the error comes from: the flights' CSV logs ---------------------------------------------------
PHASES = ("TRACKING, its first 2 s", "TRACKING, after", "LANDING")
ON_DECK_M = 0.02            # a logged frame at most this high above the deck top is not counted (on the deck)


def phase_errors(log_path: Path) -> dict[str, dict]:
    """Mean |error| per phase of a flight's log (`--log-dir`), the truth's and the truth's minus the
    controller's (what the companion's own error, the target it steers to, leaves out)."""
    import csv

    sums: dict[str, list[float]] = {}
    state, entered = None, 0.0
    with open(log_path, newline="") as f:
        for r in csv.DictReader(f):
            t = float(r["t"])
            if r["state"] != state:
                state, entered = r["state"], t
            if state not in ("TRACKING", "LANDING") or float(r["error_z"]) <= ON_DECK_M or not r["target_error_x"]:
                continue
            phase = PHASES[2] if state == "LANDING" else PHASES[0] if t - entered < 2.0 else PHASES[1]
            ex, ey = float(r["error_x"]), float(r["error_y"])
            s = sums.setdefault(phase, [0, 0.0, 0.0, 0.0, 0.0])
            s[0] += 1
            s[1] += abs(ex)
            s[2] += abs(ey)
            s[3] += abs(ex - float(r["target_error_x"]))
            s[4] += abs(ey - float(r["target_error_y"]))
    return {phase: {"frames": s[0], "mae_x": s[1] / s[0], "mae_y": s[2] / s[0], "bias_x": s[3] / s[0],
                    "bias_y": s[4] / s[0]} for phase, s in sums.items()}


def print_phases(log_dir: Path, rows: list[tuple[Row, list[Job]]]) -> None:
    print("| row | phase | frames | MAE x / y (m) | \\|truth - controller's error\\| x / y (m) |")
    print("|---|---|---|---|---|")
    for row, jobs in rows:
        logs = [log_dir / f"{job.slug}.csv" for job in jobs if (log_dir / f"{job.slug}.csv").exists()]
        per_flight = [phase_errors(path) for path in logs]
        for phase in PHASES:
            parts = [f[phase] for f in per_flight if phase in f]
            n = sum(p["frames"] for p in parts)
            if n:
                mean = {k: sum(p[k] * p["frames"] for p in parts) / n for k in ("mae_x", "mae_y", "bias_x", "bias_y")}
                print(f"| {row.name} ({len(logs)} logs) | {phase} | {n} | {mean['mae_x']:.3f} / {mean['mae_y']:.3f} | "
                      f"{mean['bias_x']:.3f} / {mean['bias_y']:.3f} |")


# -- running ----------------------------------------------------------------------------------------
def plan(seeds: int, per_flight: int, first_seed: int, only: list[int] | None,
         log_dir: Path | None) -> list[tuple[Row, list[Job]]]:
    base = paper_scenario()
    chosen = [ROWS[i - 1] for i in only] if only else list(ROWS)
    return [(row, [job for s in row_settings(row, seeds, per_flight, first_seed)
                   for job in campaign_jobs(s, base, log_dir)]) for row in chosen]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_mock.lab.beyond_paper", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="flights per row, seeds SEED.. (default 5)")
    parser.add_argument("--per-flight", type=int, default=10, help="attempts per flight (default 10: 5 x 10 = 50)")
    parser.add_argument("--seed", type=int, default=1, help="first seed (default 1)")
    parser.add_argument("--rows", type=int, nargs="+", metavar="N",
                        help=f"only these rows, 1-{len(ROWS)} (default all): " + "; ".join(
                            f"{i}: {r.name}" for i, r in enumerate(ROWS, 1)))
    parser.add_argument("--jobs", type=int, default=2, help="flights in parallel processes (default 2)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"the table (default {OUT.relative_to(ROOT)})")
    parser.add_argument("--raw", type=Path, default=RAW,
                        help=f"the flights' figures, JSON lines, appended to (default {RAW.relative_to(ROOT)})")
    parser.add_argument("--log-dir", type=Path, help="one CSV log per flight here (for traces of failures)")
    parser.add_argument("--report-only", action="store_true", help="fly nothing: write the table from --raw")
    parser.add_argument("--phases", action="store_true",
                        help="fly nothing: print each row's error per phase from the logs in --log-dir")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.per_flight < 1 or args.jobs < 1:
        parser.exit(2, f"{parser.prog}: error: --seeds, --per-flight and --jobs must be >= 1\n")
    if args.rows and not all(1 <= i <= len(ROWS) for i in args.rows):
        parser.exit(2, f"{parser.prog}: error: --rows: each must be in 1..{len(ROWS)}\n")
    command = ("python -m sitl_mock.lab.beyond_paper " + shlex.join(sys.argv[1:] if argv is None else argv)).strip()
    try:
        rows = plan(args.seeds, args.per_flight, args.seed, args.rows, args.log_dir)
        done = read_records(args.raw)
        if args.log_dir:
            args.log_dir.mkdir(parents=True, exist_ok=True)
    except (ConfigError, ValueError) as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    except OSError as exc:
        parser.exit(1, f"{parser.prog}: error: {exc.filename}: {exc.strerror}\n")
    if args.phases:
        if not args.log_dir:
            parser.exit(2, f"{parser.prog}: error: --phases reads the logs of --log-dir\n")
        print_phases(args.log_dir, rows)
        return 0
    todo = [(row, job) for row, jobs in rows for job in jobs if flight_key(job) not in done]
    commit = git_commit()
    if todo and not args.report_only:
        print(f"{len(todo)} flights to fly ({len(done)} already in {args.raw})", file=sys.stderr)
        try:
            args.raw.parent.mkdir(parents=True, exist_ok=True)
            with args.raw.open("a") as raw:
                for i, result in iter_jobs([job for _, job in todo], args.jobs):
                    record = flight_record(todo[i][0], todo[i][1], result, command, commit)
                    raw.write(json.dumps(record) + "\n")
                    raw.flush()
                    os.fsync(raw.fileno())
                    done[record["key"]] = record
        except KeyboardInterrupt:
            parser.exit(130, f"{parser.prog}: interrupted (the flights that ended are in {args.raw})\n")
        except OSError as exc:
            parser.exit(1, f"{parser.prog}: error: {args.raw}: {exc.strerror}\n")
    records = list(done.values())
    figures = [(row, row_figures([r for r in records if r["row"] == row.name])) for row in ROWS
               if any(r["row"] == row.name for r in records)]
    commands = list(dict.fromkeys(r["command"] for r in records))
    commits = list(dict.fromkeys(r["commit"] for r in records))
    return write_page(parser, args.out, render(commands, commits, figures))


if __name__ == "__main__":
    raise SystemExit(main())

"""`python -m sitl_mock.lab.results`: fly the paper's simulated experiments and write docs/results.md.

Life-long operation (section 4.2.3) at (0.5, 0.05) and (0.7, 0.07) with the
`paper` and `default` configurations, and the same-start experiment
(sections 4.2.1-4.2.2) for `paper` with and without prediction and for
`default`; our figures next to the paper's Table 2 and Figure 10. The file
is generated: it names the command, the commit, the date, the machine and
the simulator settings, so that it can be regenerated and compared.
"""
from __future__ import annotations

import argparse
import datetime
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path

from companion.config_loader import ConfigError
from sitl_mock.lab.campaign import (CampaignSettings, campaign_jobs, controller_config, machine, run_jobs,
                                same_start_summary, simulator_settings)
from sitl_mock.lab.scenarios import paper_scenario

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "results.md"
SPEEDS = ((0.5, 0.05), (0.7, 0.07))
CONTROLLERS = ("paper", "default")
FIGURE10_BOUND_M = 0.12          # section 4.2.2: "the mean error in all cases was always lower than 0.12 m"

# Table 2 of Palafox et al. 2019. (The text gives MAE_y = 0.245 m at (0.5, 0.05); the table 0.103 m.)
PAPER_TABLE2 = {
    (0.5, 0.05): {"total_test_time_s": 1072.41, "attempts": 50, "successful_landings": 50, "relocalizations": 0,
                  "max_abs_error_x_m": 0.734, "mae_x_m": 0.127, "max_abs_error_y_m": 0.653, "mae_y_m": 0.103},
    (0.7, 0.07): {"total_test_time_s": 1249.09, "attempts": 50, "successful_landings": 34, "relocalizations": 16,
                  "max_abs_error_x_m": 1.526, "mae_x_m": 0.245, "max_abs_error_y_m": 1.441, "mae_y_m": 0.232},
}

TABLE2_ROWS = (
    ("Total test time (s)", "total_test_time_s", "{:.2f}"),
    ("Attempts (land signals)", "attempts", "{:d}"),
    ("Successful landings", "successful_landings", "{:d}"),
    ("Successful landings (%)", "success_pct", "{:.0f} %"),
    ("Re-localization manoeuvres", "relocalizations", "{:d}"),
    ("max(\\|error_x\\|) (m)", "max_abs_error_x_m", "{:.3f}"),
    ("MAE_x (m)", "mae_x_m", "{:.3f}"),
    ("max(\\|error_y\\|) (m)", "max_abs_error_y_m", "{:.3f}"),
    ("MAE_y (m)", "mae_y_m", "{:.3f}"),
    ("Touchdown error, mean (m)", "touchdown_error_mean_m", "{:.3f}"),
    ("Touchdown error, max (m)", "touchdown_error_max_m", "{:.3f}"),
    ("Ground touchdowns / crashes", "ground_crashes", "{}"),
    ("Simulated time (s)", "sim_time_s", "{:.0f}"),
    ("Wall time (s)", "wall_time_s", "{:.0f}"),
)


def build_plan(cycles: int, runs: int, seed: int) -> list[CampaignSettings]:
    plan = [CampaignSettings("lifelong", controller=c, vx=vx, wz=wz, cycles=cycles, seed=seed)
            for vx, wz in SPEEDS for c in CONTROLLERS]
    plan.append(CampaignSettings("same-start", controller="paper", runs=runs, seed=seed))   # both variants
    default_prediction = controller_config("default", None).prediction.enabled
    plan.append(CampaignSettings("same-start", controller="default", runs=runs, seed=seed,
                                 prediction=default_prediction))
    return plan


def _cell(fmt: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return fmt.format(value)


def lifelong_table(flights: dict) -> list[str]:
    header = ["Study variable"]
    columns = []
    for vx, wz in SPEEDS:
        paper = dict(PAPER_TABLE2[(vx, wz)])
        paper["success_pct"] = 100.0 * paper["successful_landings"] / paper["attempts"]
        header.append(f"paper ({vx:g}, {wz:g})")
        columns.append(paper)
        for controller in CONTROLLERS:
            result = flights[(controller, vx, wz)]
            row = result.table2()
            row["success_pct"] = 100.0 * row["first_try_success_rate"]
            row["ground_crashes"] = f"{result.ground_touchdowns} / {result.crashes}"
            header.append(f"ours, `{controller}` ({vx:g}, {wz:g})")
            columns.append(row)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, key, fmt in TABLE2_ROWS:
        lines.append("| " + " | ".join([label] + [_cell(fmt, col.get(key)) for col in columns]) + " |")
    return lines


def same_start_table(boxes: list[tuple[str, dict]]) -> list[str]:
    lines = ["| controller | path | prediction | mean \\|error x\\| (m), runs' mean [min, max] | "
             "mean \\|error y\\| (m), runs' mean [min, max] | landed | below 0.12 m |",
             "|---|---|---|---|---|---|---|"]
    for controller, box in boxes:
        runs = box["runs"]
        cells = []
        for axis in "xy":
            values = [r[f"mean_abs_error_{axis}_m"] for r in runs]
            cells.append(f"{sum(values) / len(values):.3f} [{min(values):.3f}, {max(values):.3f}]")
        below = all(max(r[f"mean_abs_error_{a}_m"] for r in runs) < FIGURE10_BOUND_M for a in "xy")
        lines.append(f"| `{controller}` | {box['trajectory']} ({box['vx']:g}, {box['wz']:g}) | "
                     f"{'w/' if box['prediction'] else 'w/o'} | {cells[0]} | {cells[1]} | "
                     f"{box['landings']}/{len(runs)} | {'yes' if below else 'no'} |")
    return lines


def git_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True,
                               check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def render(command: str, cycles: int, runs: int, flights: dict, boxes: list[tuple[str, dict]], wall_s: float) -> str:
    base = paper_scenario()
    sim = simulator_settings(base)
    lines = [
        "# Results: our simulation next to the paper's",
        "",
        "Generated by `sitl_mock/lab/results.py`; do not edit by hand, run the command again. Beyond the "
        "paper's speeds and paths (issue 10's targets): [beyond_paper.md](beyond_paper.md).",
        "",
        f"- Command: `{command}`",
        f"- Commit: `{git_commit()}`",
        f"- Date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- Machine: {machine()}; all flights took {wall_s / 60:.1f} min of wall time",
        f"- Life-long attempts per flight: {cycles}{'' if cycles == 50 else ' (the paper: 50)'}; "
        f"same-start flights per box: {runs}{'' if runs == 5 else ' (the paper: 5)'}",
        "",
        "How the figures are made (lockstep harness, `sitl_mock/lab/harness.py`): physics at 1/120 s through the "
        "ArduCopter model; every 60 Hz camera frame rendered and handed to the companion core 30 ms after "
        "capture; telemetry as on the wire (attitude 50 Hz, local position 30 Hz, rangefinder 10 Hz); "
        "commands reach the autopilot 20 ms later. All figures come from the ground truth: the error is the "
        "platform centre minus the UAV centre in the UAV's heading frame (x forward, y right), sampled at "
        "every frame while the UAV is airborne (the rests on the deck are left out: they would flatter the "
        "MAE); a landing succeeds when the attempt ended in a touchdown on the deck (not a crash) and the "
        "drone was still on the deck when disarmed. An attempt is a land signal; re-localizations count "
        "every entry into RE-LOCALIZING, whatever its cause.",
        "",
        "## Life-long operation (section 4.2.3, Table 2)",
        "",
        "Circular UGV path, land signal 10 s after each takeoff, 1 s rest on the deck, one flight (seed 1).",
        "",
        *lifelong_table(flights),
        "",
        "The paper's text gives MAE_y = 0.245 m at (0.5, 0.05); its Table 2 gives 0.103 m (used here).",
        "",
        "## Same initial conditions (sections 4.2.1-4.2.2, Figure 10)",
        "",
        "One attempt per flight, land signal 30 s after tracking starts, the UGV starting when the UAV takes "
        "off; each row is a box of Figure 10 (per-run mean |error| from takeoff to touchdown, airborne "
        f"samples). The paper: every mean error below {FIGURE10_BOUND_M} m and every landing successful.",
        "",
        *same_start_table(boxes),
        "",
        "## Simulator settings",
        "",
        "Built-in defaults (`sitl_mock` dataclasses); the campaign sets only the UGV's path and speeds.",
        "",
        "| setting | value |",
        "|---|---|",
        *(f"| {key} | {value:g} |" if isinstance(value, float) else f"| {key} | {value} |"
          for key, value in sim.items()),
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_mock.lab.results", description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=50, help="life-long attempts per flight (default 50)")
    parser.add_argument("--runs", type=int, default=5, help="same-start flights per box (default 5)")
    parser.add_argument("--seed", type=int, default=1, help="first seed (default 1)")
    parser.add_argument("--jobs", type=int, default=2, help="flights in parallel processes (default 2)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"where to write (default {OUT.relative_to(ROOT)})")
    args = parser.parse_args(argv)
    if args.cycles < 1 or args.runs < 1 or args.jobs < 1:
        parser.exit(2, f"{parser.prog}: error: --cycles, --runs and --jobs must be >= 1\n")
    command = "python -m sitl_mock.lab.results " + shlex.join(sys.argv[1:] if argv is None else argv)
    try:
        plan = build_plan(args.cycles, args.runs, args.seed)
        jobs_per_campaign = [campaign_jobs(settings, paper_scenario()) for settings in plan]
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    wall0 = time.perf_counter()
    try:
        results = run_jobs([job for jobs in jobs_per_campaign for job in jobs], args.jobs)
    except KeyboardInterrupt:
        parser.exit(130, f"{parser.prog}: interrupted\n")
    wall_s = time.perf_counter() - wall0
    flights, boxes, i = {}, [], 0
    for settings, jobs in zip(plan, jobs_per_campaign):
        mine, i = results[i:i + len(jobs)], i + len(jobs)
        if settings.scenario == "lifelong":
            flights[(settings.controller, settings.vx, settings.wz)] = mine[0]
        else:
            boxes.extend((settings.controller, box) for box in same_start_summary(jobs, mine))
    return write_page(parser, args.out, render(command.strip(), args.cycles, args.runs, flights, boxes, wall_s))


def write_page(parser: argparse.ArgumentParser, path: Path, text: str) -> int:
    """Write a generated page; a file that cannot be written ends the command with its reason."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        parser.exit(1, f"{parser.prog}: error: {path}: {exc.strerror}\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

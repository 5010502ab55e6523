"""`sitl-mock sweep run|replay|report`: the command line of `sitl_mock.lab.sweep`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

PROG = "sitl-mock sweep"


def add_sweep_parser(commands) -> None:
    sweep = commands.add_parser("sweep", help="Monte-Carlo campaigns: many independent attempts over randomized "
                                              "conditions from a sweep file (config/sweeps/)")
    actions = sweep.add_subparsers(dest="sweep_command", metavar="ACTION", required=True)
    run = actions.add_parser("run", help="fly the sweep's attempts not yet in the results file")
    run.add_argument("sweep_file", metavar="SWEEP", help="sweep name (config/sweeps/NAME.yaml) or YAML file")
    run.add_argument("--out", metavar="PATH", help="results file, .parquet (needs pyarrow) or .csv "
                                                   "(default sweep-NAME.parquet, or .csv without pyarrow)")
    run.add_argument("--attempts", type=_whole, metavar="N", help="fly attempts 1..N (default: the file's)")
    where = run.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=_whole, metavar="N",
                       help="a process pool of N workers instead of Ray")
    where.add_argument("--address", metavar="ADDR", help="an existing Ray cluster (ray start --head prints it; "
                                                         "'auto' finds a local one)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=cmd_run)
    replay = actions.add_parser("replay", help="fly one attempt of a sweep alone again and print its row")
    replay.add_argument("sweep_file", metavar="SWEEP")
    replay.add_argument("--attempt", type=_whole, required=True, metavar="N")
    replay.add_argument("--plot", metavar="PNG", help="its trajectories and errors (needs matplotlib)")
    replay.add_argument("--log", metavar="CSV", help="its per-frame log")
    replay.add_argument("--config", metavar="NAME", help="another companion configuration (config/NAME.yaml or a "
                                                         "YAML file) in the attempt's conditions and seed")
    replay.set_defaults(func=cmd_replay)
    report = actions.add_parser("report", help="success rates with Wilson intervals, errors, plots, worst cases")
    report.add_argument("results", metavar="RESULTS", help="a results file of `sweep run`")
    report.add_argument("--out", required=True, metavar="DIR", help="folder for README.md and the plots")
    report.add_argument("--no-plots", action="store_true", help="markdown only (without matplotlib)")
    report.set_defaults(func=cmd_report)
    compare = actions.add_parser("compare", help="two results files of the same sweep with another config: paired "
                                                 "landings per path, exact McNemar test")
    compare.add_argument("results_a", metavar="A", help="a results file of `sweep run`")
    compare.add_argument("results_b", metavar="B", help="the same sweep's attempts with another config")
    compare.add_argument("--out", metavar="MD", help="write the markdown there instead of printing it")
    compare.set_defaults(func=cmd_compare)


def _whole(text: str) -> int:
    value = int(text) if text.isdigit() else 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text}")
    return value


def _error(message: str, status: int = 2) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return status


def cmd_run(args: argparse.Namespace) -> int:
    import dataclasses

    from sitl_mock.cli import exit_on_sigterm
    from sitl_mock.lab import sweep as sw
    from sitl_mock.lab.sweep_store import ResultStore, default_results_path

    try:
        spec = sw.load_sweep(args.sweep_file)
        if args.attempts:
            spec = dataclasses.replace(spec, attempts=args.attempts)
        out = Path(args.out) if args.out else default_results_path(args.sweep_file)
        store = ResultStore(out, spec.sweep_id)
    except ValueError as exc:                    # SweepError is a ValueError
        return _error(str(exc))
    except OSError as exc:
        return _error(f"{exc.filename}: {exc.strerror or exc}", 1)
    already = len(store.attempts() & set(range(1, spec.attempts + 1)))
    exit_on_sigterm()                   # stopped by a scheduler: the rows flown so far are kept
    executor = sw.choose_executor(args.jobs, args.address)
    workers = f"{args.jobs} processes" if args.jobs else (
        f"Ray at {args.address}" if args.address else "Ray on this machine" if executor == "ray"
        else "a process pool on all cores (ray is not installed)")
    print(f"{PROG}: {spec.source}: {spec.attempts} attempts, {already} already in {out}; {workers}",
          file=sys.stderr, flush=True)
    progress = None if args.quiet else sw.ProgressBar(spec.attempts, already)
    try:
        flown = sw.run_sweep(spec, store, executor, args.jobs, args.address, progress)
    except KeyboardInterrupt:
        return _error(f"interrupted; {len(store.attempts())} rows in {out}; the same command resumes", 130)
    except SystemExit as stop:                   # SIGTERM (exit_on_sigterm)
        return _error(f"stopped; {len(store.attempts())} rows in {out}; the same command resumes", stop.code)
    except RuntimeError as exc:
        return _error(str(exc), 1)
    done = [r for r in store.rows if r["attempt"] <= spec.attempts]
    landed = sum(r["outcome"] == "landed" for r in done)
    print(f"{PROG}: flew {flown}; {out}: {landed}/{len(done)} landed on the deck", file=sys.stderr)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from companion.config_loader import ConfigError
    from sitl_mock.lab import campaign
    from sitl_mock.lab import sweep as sw

    if args.plot and campaign.matplotlib_pyplot() is None:
        return _error("--plot needs matplotlib: pip install matplotlib", 1)
    try:
        spec = sw.load_sweep(args.sweep_file)
    except ValueError as exc:
        return _error(str(exc))
    if args.attempt > spec.attempts:
        print(f"{PROG}: note: attempt {args.attempt} is beyond the file's {spec.attempts}", file=sys.stderr)
    if args.config is not None:
        try:
            sw.load_config(args.config)
        except ConfigError as exc:
            return _error(f"--config: {exc}")
    row, result = sw.fly_attempt(spec, args.attempt, keep_trace=bool(args.plot), log_path=args.log,
                                 config=args.config)
    for key, value in row.items():
        print(f"{key}: {value}")
    if args.plot:
        title = f"{spec.source} attempt {args.attempt}: {row['path']} v {row['v_mps']:.2f} w {row['w_radps']:.3f}, " \
                f"{row['detail']}"
        campaign.plot_flight(result, title, Path(args.plot))
        print(f"{PROG}: wrote {args.plot}", file=sys.stderr)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from sitl_mock.lab.sweep_report import write_report
    from sitl_mock.lab.sweep_store import read_rows

    try:
        rows = read_rows(Path(args.results))
        files = write_report(rows, Path(args.out), Path(args.results).name, plots=not args.no_plots)
    except ValueError as exc:
        return _error(str(exc))
    except (OSError, RuntimeError) as exc:
        return _error(str(exc), 1)
    for path in files:
        print(f"{PROG}: wrote {path}", file=sys.stderr)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from sitl_mock.lab.sweep_report import comparison_lines
    from sitl_mock.lab.sweep_store import read_rows

    try:
        text = "\n".join(comparison_lines(read_rows(Path(args.results_a)), read_rows(Path(args.results_b)),
                                          Path(args.results_a).name, Path(args.results_b).name)) + "\n"
    except ValueError as exc:
        return _error(str(exc))
    except OSError as exc:
        return _error(f"{exc.filename}: {exc.strerror or exc}", 1)
    if args.out:
        Path(args.out).write_text(text)
        print(f"{PROG}: wrote {args.out}", file=sys.stderr)
    else:
        print(text, end="")
    return 0

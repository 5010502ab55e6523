"""`sitl-mock`: run the simulator as a MAVLink vehicle, like ArduPilot SITL.

`sitl-mock` alone is `sitl-mock run`: the default scenario in real time until
stopped. Other subcommands add a parser in `build_parser` and reuse
`add_run_arguments` / `scenario_from_args` for the options they share.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path

from companion.mavlink.signing import SigningError, load_key
from sitl_mock.wire.mavlink_server import DEFAULT_ENDPOINTS, Endpoint
from sitl_mock.wire.runner import DEFAULT_FRAME_PORT, Runner
from sitl_mock.lab.scenarios import ScenarioError, campaign_base, load_faults, load_scenario
from sitl_mock.sim.personality import PERSONALITIES
from sitl_mock.lab.sweep_cli import add_sweep_parser
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import TRAJECTORIES

PROG = "sitl-mock"


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line on stderr, exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _endpoint(text: str) -> str:
    try:
        Endpoint.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _port(text: str) -> int:
    value = int(text) if text.isdecimal() else -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"not a TCP port: {text}")
    return value


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that pick and pace a simulated world."""
    parser.add_argument("--scenario", metavar="NAME_OR_YAML",
                        help="scenario name (config/scenarios/NAME.yaml) or YAML file; default: built-in defaults")
    parser.add_argument("--speedup", type=_non_negative, default=1.0, metavar="N",
                        help="simulated seconds per wall second; 0 = as fast as possible (default 1)")
    parser.add_argument("--duration", type=_non_negative, metavar="S",
                        help="stop after S seconds of simulated time (default: run until stopped)")
    parser.add_argument("--mavlink", type=_endpoint, action="append", metavar="ENDPOINT",
                        help="tcpin|udpin|udpout:HOST:PORT, repeatable; replaces the defaults "
                             f"({', '.join(DEFAULT_ENDPOINTS)})")
    parser.add_argument("--frames-port", type=_port, default=DEFAULT_FRAME_PORT, metavar="PORT",
                        help=f"TCP port of the camera frame stream on 127.0.0.1; 0 disables the camera "
                             f"(default {DEFAULT_FRAME_PORT})")
    parser.add_argument("--no-camera", action="store_true", help="no camera frames (same as --frames-port 0)")
    parser.add_argument("--ugv-trajectory", choices=TRAJECTORIES, help="override the scenario's UGV trajectory")
    parser.add_argument("--vx", type=float, metavar="M/S", help="override the UGV's forward speed")
    parser.add_argument("--wz", type=float, metavar="RAD/S", help="override the UGV's yaw rate")
    parser.add_argument("--seed", type=int, help="override the scenario's random seed")
    parser.add_argument("--faults", metavar="YAML",
                        help="faults to inject (link: loss, bursts, delay, outages, garbage; camera: dropped, "
                             "frozen, black, over-exposed frames, disconnects; rangefinder: dropouts, spikes; "
                             "ekf: unhealthy, glitches; battery: sags; wind: gusts), replacing the scenario's "
                             "`faults:` (sitl_mock/sim/faults.py)")
    add_autopilot_argument(parser)


def add_autopilot_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--autopilot", choices=PERSONALITIES, default="ardupilot",
                        help="which autopilot the mock plays: ArduCopter (default; TCP 5760, 5762, UDP to 14550) "
                             "or PX4 (TCP 5760, UDP to 14540 for the companion and 14550)")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario named by --scenario with the command-line overrides applied; raises ScenarioError."""
    scenario = load_scenario(args.scenario)
    if args.faults is not None:
        scenario = dataclasses.replace(scenario, faults=load_faults(args.faults))
    ugv_changes = {key: value for key, value in (
        ("trajectory", args.ugv_trajectory), ("v_mps", args.vx), ("w_radps", args.wz)) if value is not None}
    world_changes = {"seed": args.seed} if args.seed is not None else {}
    try:
        if ugv_changes:
            world_changes["ugv"] = dataclasses.replace(scenario.world.ugv, **ugv_changes)
        if world_changes:
            scenario = dataclasses.replace(scenario, world=dataclasses.replace(scenario.world, **world_changes))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    return scenario


def frame_port_from_args(args: argparse.Namespace) -> int | None:
    return None if args.no_camera or args.frames_port == 0 else args.frames_port


def cmd_run(args: argparse.Namespace) -> int:
    try:
        scenario = scenario_from_args(args)
        key = load_key(args.signing_key) if args.signing_key else None
        runner = Runner(scenario, speedup=args.speedup, endpoints=args.mavlink,
                        frame_port=frame_port_from_args(args), signing_key=key, autopilot=args.autopilot)
    except (ScenarioError, SigningError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: {exc.strerror or exc}", file=sys.stderr)
        return 1
    frames = "no camera" if runner.frame_address is None else "camera frames on tcp %s:%d" % runner.frame_address
    pace = "as fast as possible" if args.speedup == 0 else f"{args.speedup:g}x real time"
    until = "until stopped" if args.duration is None else f"for {args.duration:g} s of sim time"
    print(f"{PROG}: scenario {args.scenario or 'default'}, MAVLink on {', '.join(runner.server.addresses)}; "
          f"{frames}; {pace} {until}", flush=True)
    runner.run(args.duration)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="MAVLink mock of ArduCopter SITL for landing on a moving ground vehicle.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = commands.add_parser("run", help="serve the simulated vehicle over MAVLink (the default)")
    add_run_arguments(run)
    run.add_argument("--signing-key", metavar="FILE",
                     help="sign and check MAVLink 2 with this key file (32 bytes, or 64 hex digits; mode 600); "
                          "the first endpoint (SERIAL0) still takes unsigned messages, as ArduPilot's does")
    run.set_defaults(func=cmd_run)
    demo = commands.add_parser("demo", help="the mock and `companion run` as two processes over MAVLink: "
                                            "takeoff-track-land cycles on the circle, judged by ground truth")
    demo.add_argument("--speedup", type=_positive_float, default=2.0, metavar="N",
                      help="simulated seconds per wall second (default 2; the companion runs in real time "
                           "on the autopilot's clock, so it must keep up)")
    demo.add_argument("--cycles", type=_positive_int, default=3, metavar="N", help="attempts (default 3)")
    demo.add_argument("--config", default=None, metavar="NAME_OR_YAML",
                      help="the companion's configuration (default: sim; with --ardupilot, ardupilot)")
    demo.add_argument("--ardupilot", default=None, metavar="BINARY",
                      help="fly ArduPilot's ArduCopter SITL (this arducopter binary, with its ship as the deck, "
                           "through `attach`) instead of the mock; copter.parm must lie next to it or in "
                           "$ARDUPILOT_SITL_PARAMS (config/ardupilot/README.md)")
    demo.add_argument("--ship-speed", type=_positive_float, default=0.5, metavar="M/S",
                      help="with --ardupilot: the ship's speed on its circle (default 0.5)")
    demo.add_argument("--ship-circle", type=_positive_float, default=24.0, metavar="M",
                      help="with --ardupilot: the diameter of the ship's circle, SIM_SHIP_PSIZE (default 24: 12 m "
                           "radius; 200 for the 100 m circle of the fast-deck targets)")
    demo.add_argument("--gps-off-in-tracking", type=_positive_float, default=None, metavar="S",
                      help="with --ardupilot: turn the SITL's GPS off (SIM_GPS1_ENABLE 0, for the rest of the run) S "
                           "seconds after the companion first reaches TRACKING; the companion should land on the "
                           "deck before ArduCopter's EKF failsafe lands elsewhere (about 8 s)")
    demo.add_argument("--link-outage-in-tracking", type=_positive_float, nargs=2, default=None,
                      metavar=("S", "D"),
                      help="with --ardupilot: the companion's link to the SITL (through a relay) silent for D seconds "
                           "from S seconds after the companion first reaches TRACKING; ArduCopter's GUID_TIMEOUT "
                           "stops the vehicle, the companion reconnects and tracks again")
    demo.add_argument("--log-dir", default=None, metavar="DIR",
                      help="keep the companion's flight logs (one CSV a flight) in DIR; by default they go to a "
                           "temporary folder, removed at the end")
    add_autopilot_argument(demo)
    demo.set_defaults(func=cmd_demo)
    attach = commands.add_parser("attach", add_help=False,
                                 help="a camera world for a real ArduPilot SITL: frames from its truth, touchdowns "
                                      "judged (`sitl-mock attach --help`)")
    attach.set_defaults(func=None)
    add_campaign_parser(commands)
    add_sweep_parser(commands)
    return parser


def _positive_float(text: str) -> float:
    value = _non_negative(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be above 0")
    return value


def _positive_int(text: str) -> int:
    value = int(text) if text.isdecimal() else 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text}")
    return value


def add_campaign_parser(commands) -> None:
    from sitl_mock.lab.campaign import PATHS, SCENARIOS, SPEED_LIMITS

    campaign = commands.add_parser("campaign", help="fly one of the paper's simulated experiments in lockstep")
    campaign.add_argument("--scenario", choices=SCENARIOS, required=True,
                          help="lifelong: section 4.2.3 (Table 2); same-start: sections 4.2.1-4.2.2 (Figure 10)")
    campaign.add_argument("--path", choices=PATHS,
                          help="the UGV's path (default: the paper's: lifelong circular, same-start linear and "
                               "circular)")
    campaign.add_argument("--vx", type=float, metavar="M/S",
                          help="UGV forward speed (default: the paper's, 0.5; random: the largest)")
    campaign.add_argument("--wz", type=float, metavar="RAD/S",
                          help="UGV yaw rate: the circle's, the square's at its corners, random: the largest "
                               "(default: the paper's, 0.05); the circle's radius is 1.2 vx / wz (wheel slip)")
    campaign.add_argument("--square-side", dest="square_side_m", type=_positive_float, metavar="M",
                          help="--path square: side length (default: the simulator scenario's, 10)")
    campaign.add_argument("--back-and-forth-leg", dest="back_and_forth_m", type=_positive_float, metavar="M",
                          help="--path back_and_forth: leg length (default: the simulator scenario's, 10)")
    campaign.add_argument("--random-segment", dest="random_segment_max_s", type=_positive_float, metavar="S",
                          help="--path random: segments last U(0, S) s (default: the simulator scenario's, 10)")
    campaign.add_argument("--wind", dest="wind_mps", type=_non_negative, metavar="M/S",
                          help="steady wind speed (default: the simulator scenario's wind)")
    campaign.add_argument("--wind-from", dest="wind_from_deg", type=float, default=0.0, metavar="DEG",
                          help="with --wind: where it blows from, 0 north, 90 east (default 0)")
    campaign.add_argument("--gust", dest="gust_std_mps", type=_non_negative, metavar="M/S",
                          help="gusts' standard deviation (default: the simulator scenario's)")
    campaign.add_argument("--speed-limits", choices=SPEED_LIMITS,
                          help="paper: the AR.Drone's 2 m/s; arducopter: WPNAV_SPEED and ANGLE_MAX of the fitted "
                               "model, also the companion's command limit (default: the simulator scenario's; "
                               "without --sim the paper's)")
    campaign.add_argument("--cycles", type=_positive_int, default=50, metavar="N",
                          help="lifelong: takeoff-tracking-landing attempts (default 50)")
    campaign.add_argument("--runs", type=_positive_int, default=5, metavar="N",
                          help="same-start: flights per box, seeds SEED..SEED+N-1 (default 5)")
    campaign.add_argument("--controller", default="default", metavar="NAME_OR_YAML",
                          help="companion configuration: paper, default (config/NAME.yaml) or a YAML file")
    campaign.add_argument("--seed", type=int, default=1, help="random seed of the (first) flight (default 1)")
    campaign.add_argument("--sim", metavar="NAME_OR_YAML",
                          help="simulator scenario to start from (config/scenarios/NAME.yaml or a YAML file; "
                               "default: built-in defaults with the paper's 2 m/s horizontal limit); the campaign sets the UGV's path")
    add_autopilot_argument(campaign)
    predict = campaign.add_mutually_exclusive_group()
    predict.add_argument("--no-prediction", dest="prediction", action="store_false", default=None,
                         help="fly without the Kalman prediction (section 3.3.2)")
    predict.add_argument("--prediction", dest="prediction", action="store_true",
                         help="fly with it (same-start: only this variant)")
    campaign.add_argument("--json", metavar="PATH", help="write the results here (default: stdout)")
    campaign.add_argument("--plot", action="store_true",
                          help="PNG plots like the paper's Figures 6-13, next to --json (needs matplotlib)")
    campaign.add_argument("--log-dir", metavar="DIR", help="one CSV log per flight in DIR")
    campaign.add_argument("--jobs", type=_positive_int, default=1, metavar="N",
                          help="independent flights in N processes (default 1)")
    campaign.set_defaults(func=cmd_campaign)


def cmd_campaign(args: argparse.Namespace) -> int:
    import json

    from sitl_mock.lab import campaign

    if args.plot and campaign.matplotlib_pyplot() is None:
        print(f"{PROG}: error: --plot needs matplotlib: pip install matplotlib", file=sys.stderr)
        return 1
    log_dir = Path(args.log_dir) if args.log_dir else None
    try:
        settings = campaign.CampaignSettings(
            scenario=args.scenario, controller=args.controller, vx=args.vx, wz=args.wz, cycles=args.cycles,
            runs=args.runs, prediction=args.prediction, seed=args.seed, sim=args.sim, autopilot=args.autopilot,
            path=args.path, square_side_m=args.square_side_m, back_and_forth_m=args.back_and_forth_m,
            random_segment_max_s=args.random_segment_max_s, wind_mps=args.wind_mps,
            wind_from_deg=args.wind_from_deg, gust_std_mps=args.gust_std_mps, speed_limits=args.speed_limits)
        base = campaign_base(args.sim)
        jobs = campaign.campaign_jobs(settings, base, log_dir, keep_trace=args.plot)
        if log_dir:
            log_dir.mkdir(parents=True, exist_ok=True)
    except ValueError as exc:                        # ConfigError and ScenarioError are ValueErrors
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: {args.log_dir}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        results = campaign.run_jobs(jobs, args.jobs)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    summary = campaign.summarize(settings, jobs, results)
    text = json.dumps(_json_safe(summary), indent=2)
    try:
        if args.json:
            Path(args.json).write_text(text + "\n")
        else:
            print(text)
        if args.plot:
            prefix = Path(args.json).with_suffix("") if args.json else Path("campaign")
            for path in campaign.plot_campaign(settings, jobs, results, summary, prefix):
                print(f"{PROG}: wrote {path}", file=sys.stderr)
    except OSError as exc:
        print(f"{PROG}: error: {exc.filename or args.json}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0


def _json_safe(value):
    """NaN (no data, e.g. no landing) as null: JSON has no NaN."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def exit_on_sigterm() -> None:
    """SIGTERM (kill, a supervisor or a cluster's scheduler) exits through Python, so cleanup runs: the demo
    stops the processes it started (killed by the default action, it left its companion running, which then held
    the next SITL's only SERIAL0 client slot), a sweep writes the rows it has not yet flushed."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


def cmd_demo(args: argparse.Namespace) -> int:
    exit_on_sigterm()
    log_dir = Path(args.log_dir) if args.log_dir else None
    if log_dir is not None:
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"{PROG} demo: error: {args.log_dir}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if args.ardupilot is None and args.gps_off_in_tracking is not None:
        print(f"{PROG} demo: error: --gps-off-in-tracking needs --ardupilot (in the mock, a GPS loss is "
              "ekf.gps_losses in a faults file: sitl-mock --faults FILE)", file=sys.stderr)
        return 2
    if args.ardupilot is None and args.link_outage_in_tracking is not None:
        print(f"{PROG} demo: error: --link-outage-in-tracking needs --ardupilot (in the mock, a link outage is "
              "link.outages in a faults file: sitl-mock --faults FILE)", file=sys.stderr)
        return 2
    if args.gps_off_in_tracking is not None and args.link_outage_in_tracking is not None:
        print(f"{PROG} demo: error: --gps-off-in-tracking and --link-outage-in-tracking: one fault a run",
              file=sys.stderr)
        return 2
    if args.ardupilot is None:
        from sitl_mock.lab.demo import main as demo_main
        return demo_main(speedup=args.speedup, cycles=args.cycles, config=args.config or "sim",
                         autopilot=args.autopilot, log_dir=log_dir)
    from sitl_mock.lab.ardupilot_demo import SitlError, run_ardupilot_demo
    try:
        ok, summary = run_ardupilot_demo(args.ardupilot, args.cycles, args.ship_speed, args.config or "ardupilot",
                                         echo=lambda text: print(text, flush=True), ship_circle_m=args.ship_circle,
                                         log_dir=log_dir, gps_off_in_tracking_s=args.gps_off_in_tracking,
                                         link_outage_in_tracking=args.link_outage_in_tracking)
    except SitlError as exc:
        print(f"{PROG} demo: {exc}", file=sys.stderr)
        return 2
    print(summary, flush=True)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # No subcommand means `run`: `sitl-mock --speedup 5` is `sitl-mock run --speedup 5`.
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv.insert(0, "run")
    if argv[0] == "attach":                  # its own parser: sitl_mock.wire.attach
        from sitl_mock.wire.attach import run_attach
        return run_attach(argv[1:])
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format=f"{PROG}: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

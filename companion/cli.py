"""The `companion` command: the flight service, operator signals, and tools for a real camera.

    companion run           fly: the service systemd starts on the drone
    companion replay        run a recorded flight through the core again
    companion signal        send takeoff, land or abort to a running companion
    companion detect        the deck detector on camera frames, as annotated pictures
    companion calibrate     camera intrinsics from chessboard views
    companion check-config  validate a configuration file

Every error is one line on stderr. Exit status: 0 done, 1 the operation
failed (no answer, refused, too few boards, unreadable camera), 2 the command
line or the configuration is wrong, 130 interrupted.
systemd/companion.service does not restart on 2: restarting cannot fix it.
Each command imports what it needs when it runs, so `--help` stays instant
and does not load OpenCV or pymavlink.
"""
from __future__ import annotations

import argparse
import asyncio
import re
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from companion.config_loader import ConfigError
from companion.frame_protocol import DEFAULT_HOST, DEFAULT_PORT
from companion.mavlink.connection import DEFAULT_COMPONENT, DEFAULT_CONNECTION

DEFAULT_CAMERA = f"sim:{DEFAULT_HOST}:{DEFAULT_PORT}"     # camera.DEFAULT_SOURCE, without loading OpenCV
DEFAULT_CONFIG = "default"
MISSIONS = ("wait", "cycles")
SIGNAL_NAMES = ("takeoff", "land", "abort")

EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130


def _version() -> str:
    try:
        return version("moving-platform-landing")
    except PackageNotFoundError:
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        # argparse prints the usage and then the message; one line is the rule here.
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _error(args: argparse.Namespace, message: object) -> None:
    print(f"companion {args.command}: {message}", file=sys.stderr)


# -- argument types: a bad value is a one-line usage error naming it -----------------------------
def _positive_int(text: str) -> int:
    if not text.isdecimal() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return int(text)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return value


def _mavlink_id(text: str) -> int:
    if not text.isdecimal() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"{text!r} is not a MAVLink id (1..255)")
    return int(text)


def _mavlink_link_id(text: str) -> int:
    if not text.isdecimal() or not 0 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"{text!r} is not a signing link id (0..255)")
    return int(text)


def _board(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"(\d+)[xX](\d+)", text)
    # findChessboardCorners needs more than two inner corners each way.
    if match is None or min(int(match[1]), int(match[2])) < 3:
        raise argparse.ArgumentTypeError(f"{text!r} is not COLSxROWS of inner corners, each at least 3 (e.g. 9x6)")
    return int(match[1]), int(match[2])


# -- commands ------------------------------------------------------------------------------------
def _cmd_run(args: argparse.Namespace) -> int:
    if args.cycles is not None and args.mission != "cycles":
        _error(args, "--cycles needs --mission cycles")
        return EXIT_USAGE
    from companion.app import run_service
    from companion.mavlink.connection import LinkError

    try:
        return run_service(args)
    except LinkError as exc:           # a --connect that cannot be parsed
        _error(args, exc)
        return EXIT_USAGE


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.replay import replay

    return replay(args)


def _cmd_signal(args: argparse.Namespace) -> int:
    from companion.mavlink.connection import LinkError, parse_connection
    from companion.mavlink.signing import Signing, load_key
    from companion.signal import send_signal

    try:
        parse_connection(args.connect)
        signing = Signing(load_key(args.signing_key), args.signing_link_id) if args.signing_key else None
    except LinkError as exc:
        _error(args, exc)
        return EXIT_USAGE
    try:
        result = asyncio.run(send_signal(args.connect, args.signal, args.target_system,
                                         args.target_component, args.timeout, signing=signing))
    except LinkError as exc:
        _error(args, exc)
        return EXIT_FAILED
    print(f"{args.signal} ({result.command}): {result.result}")
    return 0 if result.accepted else EXIT_FAILED


def _cmd_detect(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.core.detection import PlatformDetector
    from companion.tools import FrameSource, ToolError, annotate, describe, prepare_folder, quiet_opencv, write_png

    config = load_config(args.config)
    detector = PlatformDetector(config.detection, lens=config.camera.lens())     # as the pipeline's
    quiet_opencv()
    found = count = 0
    try:
        with FrameSource(args.camera) as source:
            prepare_folder(args.out)
            for count, frame in enumerate(source.frames(args.frames), 1):
                detection = detector.detect(frame)
                found += detection is not None
                write_png(args.out / f"frame_{count - 1:05d}.png", annotate(frame, detection))
                print(describe(count - 1, detection), flush=True)
    except ToolError as exc:
        _error(args, exc)
        return EXIT_FAILED
    print(f"deck found in {found} of {count} frames; annotated PNGs in {args.out}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from companion.calibration import (MIN_VIEWS, ROUGH_RMS_PX, Board, BoardCollector, CalibrationError,
                                       calibrate, save_calibration)
    from companion.tools import FrameSource, ToolError, quiet_opencv

    if args.frames < MIN_VIEWS:
        _error(args, f"--frames {args.frames}: a calibration needs at least {MIN_VIEWS} views")
        return EXIT_USAGE
    board = Board(*args.board, args.square)
    collector = BoardCollector(board, args.frames)
    quiet_opencv()
    read = 0
    try:
        with FrameSource(args.camera) as source:
            # A file or folder ends by itself; a live camera runs until enough distinct views are kept.
            for read, frame in enumerate(source.frames(sys.maxsize), 1):
                if collector.add(frame):
                    print(f"view {len(collector.image_points)}/{args.frames} from frame {read - 1}", flush=True)
                    if collector.full:
                        break
        calibration = calibrate(collector)
        save_calibration(args.out, calibration, board)
    except (ToolError, CalibrationError) as exc:
        _error(args, f"{exc} (read {read} frames)" if isinstance(exc, CalibrationError) else exc)
        return EXIT_FAILED
    K = calibration.K
    print(f"fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px, "
          f"distortion {' '.join(f'{d:.4f}' for d in calibration.dist)}")
    rough = f" (above {ROUGH_RMS_PX:g} px: check the board is flat and sharp)" if calibration.rms_px > ROUGH_RMS_PX else ""
    print(f"rms reprojection error {calibration.rms_px:.3f} px over {calibration.views} views{rough}; "
          f"written to {args.out}")
    return 0


def _cmd_check_config(args: argparse.Namespace) -> int:
    import math

    from companion.config import load_config

    c = load_config(args.file)
    cam = c.camera
    model = "calibrated K" if cam.K is not None else f"hfov {math.degrees(cam.hfov_rad):.1f} deg"
    print(f"ok: {args.file}")
    print(f"  camera {cam.width}x{cam.height}, {model}; deck {c.platform_size_m:g} m")
    print(f"  detection {c.detection.method} (centroid {c.detection.centroid}); height {c.height.source}; "
          f"prediction {'on, ' + c.prediction.q_model if c.prediction.enabled else 'off'}")
    print(f"  tracking at {c.control.tracking_height_m:g} m, takeoff to {c.mission.takeoff_altitude_m:g} m, "
          f"loss timeout {c.mission.loss_timeout_s:g} s; cycles {c.cycles.attempts}")
    s = c.service
    print(f"  service: autopilot {s.link.autopilot} on {s.link.connect}, camera {s.camera.source}; hold mode {s.safety.hold_mode}, "
          f"battery low at {s.safety.battery_low_pct:g} %; logs in {s.log.folder}")
    return 0


# -- the parser ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="companion",
                     description="Companion-computer program that lands a multicopter on a moving platform.")
    parser.add_argument("--version", action="version", version=f"companion {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def command(name: str, help_text: str, handler) -> argparse.ArgumentParser:
        sub = commands.add_parser(name, help=help_text, description=help_text)
        sub.set_defaults(handler=handler)
        return sub

    config_help = "configuration: a YAML path, or the name of one in config/ (default: %(default)s)"
    source_help = "a device (0, /dev/video0), a video file, a folder of images, or a stream URL"

    run = command("run", "fly: connect to the autopilot and the camera and run the mission", _cmd_run)
    run.add_argument("--connect", metavar="URL",
                     help="the autopilot: tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT or DEVICE[,BAUD] "
                          f"(default: the config's service.link.connect, {DEFAULT_CONNECTION}, the simulator)")
    run.add_argument("--camera", metavar="SRC",
                     help="the downward camera (default: the config's service.camera.source, "
                          f"{DEFAULT_CAMERA}, the simulator's frame stream)")
    run.add_argument("--config", default=DEFAULT_CONFIG, metavar="FILE", help=config_help)
    run.add_argument("--mission", choices=MISSIONS, default="wait",
                     help="wait: take off, land and abort on operator signals; "
                          "cycles: the paper's automated takeoff-track-land cycles (default: %(default)s)")
    run.add_argument("--cycles", type=_positive_int, metavar="N",
                     help="with --mission cycles: this many cycles (default: the config's cycles.attempts)")
    run.add_argument("--record", type=Path, metavar="DIR", help="record frames and telemetry here, for replay")
    run.add_argument("--log-dir", type=Path, metavar="DIR", help="write the flight log here")

    replay = command("replay", "run a recording of `companion run --record` through the core again", _cmd_replay)
    replay.add_argument("recording", type=Path, metavar="DIR", help="a folder written by run --record")
    replay.add_argument("--config", default=DEFAULT_CONFIG, metavar="FILE", help=config_help)
    replay.add_argument("--log-dir", type=Path, metavar="DIR", help="write the replayed flight log here")

    signal = command("signal", "send takeoff, land or abort to a running companion and print its answer",
                     _cmd_signal)
    signal.add_argument("signal", choices=SIGNAL_NAMES, help="takeoff (NAV_TAKEOFF), land (NAV_LAND) or "
                                                             "abort (DO_GO_AROUND)")
    signal.add_argument("--connect", default=DEFAULT_CONNECTION, metavar="URL",
                        help="a MAVLink port that reaches the companion, like a ground station's (default: "
                             "%(default)s)")
    signal.add_argument("--target-system", type=_mavlink_id, metavar="N",
                        help="the companion's system id (default: the autopilot's, which the companion uses)")
    signal.add_argument("--target-component", type=_mavlink_id, default=DEFAULT_COMPONENT, metavar="N",
                        help="the companion's component id (default: %(default)s)")
    signal.add_argument("--timeout", type=_positive_float, default=5.0, metavar="S",
                        help="seconds to wait for the autopilot, and then for the answer (default: %(default)s)")
    signal.add_argument("--signing-key", metavar="FILE",
                        help="sign with this key file (32 bytes, or 64 hex digits; mode 600), as a signed "
                             "companion requires")
    signal.add_argument("--signing-link-id", type=_mavlink_link_id, default=2, metavar="N",
                        help="the link id in the signatures, distinct from the companion's (default: %(default)s)")

    detect = command("detect", "run the deck detector on camera frames and write annotated PNGs", _cmd_detect)
    detect.add_argument("--camera", required=True, metavar="SRC", help=source_help)
    detect.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder for the annotated PNGs")
    detect.add_argument("--config", default=DEFAULT_CONFIG, metavar="FILE",
                        help="its detection thresholds are used; " + config_help)
    detect.add_argument("--frames", type=_positive_int, default=30, metavar="N",
                        help="at most this many frames (default: %(default)s)")

    calibrate = command("calibrate", "calibrate the camera from views of a chessboard (OpenCV)", _cmd_calibrate)
    calibrate.add_argument("--camera", required=True, metavar="SRC", help=source_help)
    calibrate.add_argument("--board", required=True, type=_board, metavar="COLSxROWS",
                           help="inner corners of the chessboard, as OpenCV counts them (a board of 10x7 squares "
                                "is 9x6)")
    calibrate.add_argument("--square", required=True, type=_positive_float, metavar="METRES",
                           help="side of one square, in metres")
    calibrate.add_argument("--out", required=True, type=Path, metavar="FILE",
                           help="calibration file to write: .yaml, .yml or .xml (OpenCV FileStorage)")
    calibrate.add_argument("--frames", type=_positive_int, default=20, metavar="N",
                           help="distinct board views to use; move the board between them (default: %(default)s)")

    check = command("check-config", "validate a configuration file and summarise it", _cmd_check_config)
    check.add_argument("file", metavar="FILE", help="a YAML path, or the name of one in config/")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except ConfigError as exc:
        _error(args, exc)
        return EXIT_USAGE
    except KeyboardInterrupt:
        _error(args, "interrupted")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())

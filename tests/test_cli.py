"""The `companion` command: one-line errors and exit codes, signals over the wire, the camera tools.

Commands run in-process through `main(argv)`, so an unexpected traceback fails
the test instead of being printed. Signals go through the mock autopilot,
which passes commands for component 191 on to a fake companion on its second
port. The camera tools read a video rendered by the simulator's camera and
chessboard views made by warping a drawn board with known intrinsics.
"""
from __future__ import annotations

import math
import subprocess
import sys
import re
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.calibration import load_calibration
from companion.cli import main
from companion.mavlink.connection import DEFAULT_COMPONENT
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformPose
from sitl_mock.wire.runner import Runner
from sitl_mock.sim.scenario import Scenario

SUBCOMMANDS = ("run", "replay", "signal", "detect", "calibrate", "check-config")


def run_cli(capsys, *argv: str) -> tuple[int, str, list[str]]:
    """Exit code, stdout and the lines of stderr of `companion argv...`."""
    try:
        code = main(list(argv))
    except SystemExit as exc:             # argparse: --help, --version and usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err.splitlines()


def assert_one_line_error(err: list[str], *words: str) -> None:
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    for word in words:
        assert word in err[0], err[0]


# -- basics -------------------------------------------------------------------------------------
def test_version_and_every_subcommands_help(capsys):
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and out.startswith("companion ")
    for name in SUBCOMMANDS:
        code, out, err = run_cli(capsys, name, "--help")
        assert code == 0 and out.startswith(f"usage: companion {name}") and not err


def test_the_command_line_parses_without_loading_pymavlink_and_its_component_is_the_onboard_computers():
    probe = ("import sys, companion.cli as c; c.build_parser().parse_args(['run']); "
             "print(any(m.startswith('pymavlink') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
    assert DEFAULT_COMPONENT == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER


@pytest.mark.parametrize("argv, words", [
    ((), ["COMMAND"]),
    (("fly",), ["fly"]),
    (("detect", "--out", "x"), ["--camera"]),
    (("calibrate", "--camera", "0", "--board", "9by6", "--square", "0.03", "--out", "c.yaml"), ["--board", "9by6"]),
    (("calibrate", "--camera", "0", "--board", "9x6", "--square", "-1", "--out", "c.yaml"), ["--square", "-1"]),
    (("signal", "land", "--target-component", "300"), ["300", "1..255"]),
    (("run", "--mission", "cycles", "--cycles", "0"), ["--cycles"]),
])
def test_a_bad_command_line_is_one_line_and_exit_2(capsys, argv, words):
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert_one_line_error(err, *words)


# -- check-config ------------------------------------------------------------------------------
def test_check_config_accepts_the_shipped_configs_and_summarises_them(capsys):
    for name in ("default", "paper"):
        code, out, err = run_cli(capsys, "check-config", name)
        assert code == 0 and not err
        assert out.splitlines()[0] == f"ok: {name}" and "camera 640x480" in out


def test_check_config_with_an_unknown_key_names_it_in_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("detection:\n  hue_lo_max: 12\n")
    code, _, err = run_cli(capsys, "check-config", str(bad))
    assert code == 2
    assert_one_line_error(err, "hue_lo_max", "unknown key", "allowed")


def test_check_config_of_a_missing_file_is_one_line(capsys, tmp_path):
    code, _, err = run_cli(capsys, "check-config", str(tmp_path / "nope.yaml"))
    assert code == 2
    assert_one_line_error(err, "nope.yaml", "no such file")


# -- run: the lead's app (replay: tests/test_replay.py) ----------------------------------------
def test_run_with_a_bad_connection_string_is_one_line_and_exit_2(capsys):
    code, _, err = run_cli(capsys, "run", "--connect", "tcp:localhost")
    assert code == 2
    assert_one_line_error(err, "tcp:localhost", "expected")


def test_run_refuses_cycles_without_the_cycles_mission(capsys):
    code, _, err = run_cli(capsys, "run", "--cycles", "3")
    assert code == 2
    assert_one_line_error(err, "--cycles", "--mission cycles")


# -- signal ------------------------------------------------------------------------------------
class FakeCompanion:
    """A companion on the mock's second port: answers every COMMAND_LONG for (1, 191) with `results`."""

    def __init__(self, port: int, results: dict[int, int]):
        self.results = results
        self.received: list[int] = []
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=191)
        assert self.conn.wait_heartbeat(timeout=5.0) is not None     # the mock has taken us on
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.05)
            if msg is None or (msg.target_system, msg.target_component) != (1, 191):
                continue
            self.received.append(msg.command)
            if msg.command in self.results:
                self.conn.mav.command_ack_send(msg.command, self.results[msg.command], 0, 0,
                                               msg.get_srcSystem(), msg.get_srcComponent())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


@pytest.fixture
def mock_and_companion():
    runner = Runner(Scenario(), speedup=10, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"],
                    frame_port=None).start()
    companion = FakeCompanion(runner.server.tcp_ports[1], {
        mavlink.MAV_CMD_NAV_LAND: mavlink.MAV_RESULT_ACCEPTED,
        mavlink.MAV_CMD_DO_GO_AROUND: mavlink.MAV_RESULT_DENIED,
    })
    yield f"tcp:127.0.0.1:{runner.server.tcp_ports[0]}", companion
    companion.close()
    runner.stop()


def test_signal_land_reaches_the_companion_and_exits_0_on_accepted(capsys, mock_and_companion):
    url, companion = mock_and_companion
    code, out, err = run_cli(capsys, "signal", "land", "--connect", url)
    assert (code, out, err) == (0, "land (NAV_LAND): ACCEPTED\n", [])
    assert companion.received == [mavlink.MAV_CMD_NAV_LAND]


def test_signal_refused_by_the_companion_exits_1_with_its_result(capsys, mock_and_companion):
    url, companion = mock_and_companion
    code, out, err = run_cli(capsys, "signal", "abort", "--connect", url)
    assert (code, out, err) == (1, "abort (DO_GO_AROUND): DENIED\n", [])


def test_signal_nobody_answers_is_one_line_and_exit_1(capsys, mock_and_companion):
    url, companion = mock_and_companion
    code, out, err = run_cli(capsys, "signal", "takeoff", "--connect", url, "--timeout", "0.6")
    assert code == 1 and not out
    assert_one_line_error(err, "NAV_TAKEOFF", "no COMMAND_ACK", "1/191")
    assert companion.received == [mavlink.MAV_CMD_NAV_TAKEOFF] * 3        # resent, as the command protocol says


def test_signal_with_a_bad_connection_string_is_one_line_and_exit_2(capsys):
    code, _, err = run_cli(capsys, "signal", "land", "--connect", "tcp:localhost")
    assert code == 2
    assert_one_line_error(err, "tcp:localhost", "expected")


# -- detect ------------------------------------------------------------------------------------
DECK = PlatformPose(north=10.0, east=-4.0, yaw=0.4)


def deck_video(path: Path, offsets_ne_m: list[tuple[float, float]], height_m: float = 3.0) -> list[np.ndarray]:
    """A video of the deck seen from height_m above it, one frame per camera offset; the true centroids."""
    cam = DownwardCamera(CameraConfig(), seed=5)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    truths = []
    for north, east in offsets_ne_m:
        # The camera sits 0.15 m ahead of the body origin; nose north.
        p_body = np.array([DECK.north + north - 0.15, DECK.east + east, -DECK.height_m - height_m])
        writer.write(cam.render(p_body, 0.0, 0.0, 0.0, DECK))
        truths.append(np.array(cam.project(DECK.p_world_top, p_body, 0.0, 0.0, 0.0)))
    writer.release()
    return truths


def test_detect_on_a_video_writes_annotated_pngs_and_finds_the_deck(capsys, tmp_path):
    video = tmp_path / "deck.avi"
    truths = deck_video(video, [(0.0, 0.0), (0.5, -0.3), (-0.6, 0.4), (0.2, 0.8)])
    out_dir = tmp_path / "annotated"
    code, out, err = run_cli(capsys, "detect", "--camera", str(video), "--out", str(out_dir), "--frames", "3")
    assert code == 0 and not err
    pngs = sorted(out_dir.glob("*.png"))
    assert [p.name for p in pngs] == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
    lines = out.splitlines()
    assert lines[-1].startswith("deck found in 3 of 3 frames")
    for line, truth in zip(lines[:3], truths):
        match = re.match(r"frame \d+: deck at \(([\d.]+), ([\d.]+)\) px, area \d+ px, confidence ([\d.]+)", line)
        assert match, line
        assert np.hypot(*(np.array([float(match[1]), float(match[2])]) - truth)) < 3.0, line
    # The annotation is drawn: the picture differs from the frame it was made from.
    _, first_frame = cv2.VideoCapture(str(video)).read()
    assert np.count_nonzero(cv2.imread(str(pngs[0])) != first_frame) > 500


def test_detect_of_a_missing_camera_file_is_one_line_and_exit_1(capsys, tmp_path):
    code, _, err = run_cli(capsys, "detect", "--camera", str(tmp_path / "none.avi"), "--out", str(tmp_path / "o"))
    assert code == 1
    assert_one_line_error(err, "none.avi", "no such file")


def test_detect_does_not_take_the_simulators_stream(capsys, tmp_path):
    code, _, err = run_cli(capsys, "detect", "--camera", "sim:127.0.0.1:5600", "--out", str(tmp_path))
    assert code == 1
    assert_one_line_error(err, "sim:127.0.0.1:5600")


# -- calibrate ---------------------------------------------------------------------------------
W, H, F_PX = 640, 480, 400.0
K_TRUE = np.array([[F_PX, 0.0, W / 2], [0.0, F_PX, H / 2], [0.0, 0.0, 1.0]])
COLS, ROWS, SQUARE_M, TEXEL_PX = 9, 6, 0.03, 40
POSES = [   # Rodrigues rotation (rad) and the board centre in the camera frame (m)
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.45)), ((0.4, 0.0, 0.1), (0.02, 0.0, 0.5)),
    ((-0.4, 0.0, -0.1), (-0.02, 0.01, 0.5)), ((0.0, 0.4, 0.2), (0.0, 0.02, 0.5)),
    ((0.0, -0.4, 0.0), (0.03, -0.02, 0.55)), ((0.3, 0.3, 0.3), (-0.05, 0.0, 0.5)),
    ((-0.3, 0.3, -0.2), (0.05, 0.03, 0.5)), ((0.3, -0.3, 0.0), (0.0, -0.04, 0.45)),
]


def chessboard_views(folder: Path) -> None:
    """PNG views of a COLSxROWS (inner corners) board through K_TRUE, one per pose in POSES."""
    texture = np.full(((ROWS + 3) * TEXEL_PX, (COLS + 3) * TEXEL_PX), 255, np.uint8)
    for r in range(ROWS + 1):
        for c in range(COLS + 1):
            if (r + c) % 2 == 0:
                texture[(r + 1) * TEXEL_PX:(r + 2) * TEXEL_PX, (c + 1) * TEXEL_PX:(c + 2) * TEXEL_PX] = 0
    # Board metres -> texture pixels: the first inner corner is at texel (2, 2) squares.
    texel_from_board = np.array([[TEXEL_PX / SQUARE_M, 0, 2 * TEXEL_PX], [0, TEXEL_PX / SQUARE_M, 2 * TEXEL_PX],
                                 [0, 0, 1.0]])
    # Rendered at twice the size and averaged down, for anti-aliased edges; pixel centres line up so.
    big_from_img = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1.0]])
    centre_m = np.array([(COLS - 1) * SQUARE_M / 2, (ROWS - 1) * SQUARE_M / 2, 0.0])
    folder.mkdir()
    for i, (rvec, centre_cam_m) in enumerate(POSES):
        R = cv2.Rodrigues(np.array(rvec))[0]
        t = np.array(centre_cam_m) - R @ centre_m
        img_from_board = K_TRUE @ np.column_stack([R[:, 0], R[:, 1], t])     # the plane z = 0 (Zhang)
        H_big = big_from_img @ img_from_board @ np.linalg.inv(texel_from_board)
        big = cv2.warpPerspective(texture, H_big, (2 * W, 2 * H), flags=cv2.INTER_LINEAR, borderValue=128)
        view = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), cv2.cvtColor(view, cv2.COLOR_GRAY2BGR))


def test_calibrate_recovers_the_focal_length_and_writes_a_loadable_file(capsys, tmp_path):
    chessboard_views(tmp_path / "views")
    out_file = tmp_path / "camera.yaml"
    code, out, err = run_cli(capsys, "calibrate", "--camera", str(tmp_path / "views"), "--board", f"{COLS}x{ROWS}",
                             "--square", str(SQUARE_M), "--out", str(out_file), "--frames", str(len(POSES)))
    assert code == 0 and not err, err
    assert f"over {len(POSES)} views" in out

    fs = cv2.FileStorage(str(out_file), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    assert (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())) == (W, H)
    assert fs.getNode("distortion_coefficients").mat().size == 5 and fs.getNode("rms").real() < 0.5
    fs.release()
    assert K[0, 0] == pytest.approx(F_PX, rel=0.02) and K[1, 1] == pytest.approx(F_PX, rel=0.02)
    assert K[0, 2] == pytest.approx(K_TRUE[0, 2], abs=3.0) and K[1, 2] == pytest.approx(K_TRUE[1, 2], abs=3.0)

    model = load_calibration(out_file)
    assert (model.width, model.height) == (W, H) and len(model.dist) == 5
    assert np.allclose(model.matrix(), K)
    assert model.hfov_rad == pytest.approx(2 * math.atan(W / (2 * K[0, 0])))


def test_calibrate_with_too_few_boards_refuses_in_one_line(capsys, tmp_path):
    views = tmp_path / "views"
    chessboard_views(views)
    for png in sorted(views.glob("*.png"))[3:]:
        cv2.imwrite(str(png), np.full((H, W, 3), 128, np.uint8))       # no board in these
    out_file = tmp_path / "camera.yaml"
    code, _, err = run_cli(capsys, "calibrate", "--camera", str(views), "--board", f"{COLS}x{ROWS}",
                           "--square", str(SQUARE_M), "--out", str(out_file))
    assert code == 1 and not out_file.exists()
    assert_one_line_error(err, "only 3 view(s)", "9x6", "need at least")


def test_load_calibration_names_what_is_wrong_with_a_file(tmp_path):
    from companion.config_loader import ConfigError

    with pytest.raises(ConfigError, match="no such calibration file"):
        load_calibration(tmp_path / "none.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(ConfigError, match="camera_matrix is missing"):
        load_calibration(broken)


def test_a_config_names_its_camera_calibration_file_and_the_detector_gets_the_lens(tmp_path):
    from companion.config import load_config
    from companion.config_loader import ConfigError
    from companion.core.pipeline import Pipeline

    K = np.array([[420.0, 0.0, 322.0], [0.0, 421.0, 238.0], [0.0, 0.0, 1.0]])
    dist = np.array([[-0.2, 0.05, 0.001, 0.0, 0.0]])
    fs = cv2.FileStorage(str(tmp_path / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    (tmp_path / "drone.yaml").write_text("extends: default\ncamera:\n  calibration: calib.yaml\n")
    config = load_config(str(tmp_path / "drone.yaml"))
    assert np.allclose(config.camera.matrix(), K) and config.camera.dist == pytest.approx(tuple(dist.ravel()))
    assert config.camera.mount_body_m == load_config("default").camera.mount_body_m     # the rest kept
    lens_K, lens_dist = Pipeline(config).colour._lens
    assert np.allclose(lens_K, K) and np.allclose(lens_dist, dist.ravel())
    (tmp_path / "both.yaml").write_text("extends: default\ncamera:\n  calibration: calib.yaml\n  dist: [0.1]\n")
    with pytest.raises(ConfigError, match="calibration and dist both given"):
        load_config(str(tmp_path / "both.yaml"))
    (tmp_path / "missing.yaml").write_text("camera:\n  calibration: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="no such calibration file"):
        load_config(str(tmp_path / "missing.yaml"))

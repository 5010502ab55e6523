"""`companion replay`: a recording run through the core again offline, its flight log and summary.

The recording is made with the flight's own `Recorder` from frames the
simulator's camera renders of a drone hovering 4 m above a still deck, with the
telemetry such a hover reports, so the true offset of the deck is known.
"""
from __future__ import annotations

import csv
import math
import shutil
from datetime import datetime

import pytest

from companion.camera import T_SIM, Frame
from companion.cli import main
from companion.config import load_config
from companion.flight_log import INDEX_NAME, FlightLog, Recorder, RecordingError
from companion.core.mission import LANDED_IN_AIR, LANDED_ON_GROUND, MODE_GUIDED, State
from companion.core.pipeline import Telemetry
from companion.core.pipeline import initial_state
from companion.replay import replay_recording
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformPose

FRAMES, RATE_HZ, T0 = 20, 60.0, 100.0
HEIGHT_M, DECK_TOP_M = 4.0, 0.5
YAW = 0.3
OFFSET_LEVEL = (0.5, 0.2)          # the deck's centre from the UAV: forward, right (m)


def hover_telemetry(k: int, **changes) -> Telemetry:
    """Armed, in the air in GUIDED, HEIGHT_M above the deck top; local origin and home on the deck top."""
    values = dict(yaw=YAW, p_local=(0.0, 0.0, -HEIGHT_M), v_local=(0.0, 0.0, 0.0), range_m=HEIGHT_M,
                  range_age_s=(k % 6) / RATE_HZ, alt_above_home_m=HEIGHT_M, armed=True, mode=MODE_GUIDED,
                  landed_state=LANDED_IN_AIR)
    return Telemetry(**{**values, **changes})


def record(folder, telemetry=hover_telemetry, frames: int = FRAMES, rate_hz: float = RATE_HZ,
           deck_in_view=lambda k: True) -> None:
    # A small ground tile: it takes milliseconds to make instead of most of a second.
    camera = DownwardCamera(CameraConfig(texture_size_px=512), seed=1)
    fwd, right = OFFSET_LEVEL
    c, s = math.cos(YAW), math.sin(YAW)
    deck = PlatformPose(c * fwd - s * right, s * fwd + c * right, 0.2, height_m=DECK_TOP_M)
    far_away = PlatformPose(100.0, 0.0, 0.0, height_m=DECK_TOP_M)
    p_world_body = [0.0, 0.0, -(DECK_TOP_M + HEIGHT_M)]      # the simulator's world: ground at z = 0
    recorder = Recorder(folder)
    for k in range(frames):
        image = camera.render(p_world_body, 0.0, 0.0, YAW, deck if deck_in_view(k) else far_away)
        recorder.write(Frame(k, T0 + k / rate_hz, image, T_SIM), telemetry(k))
    recorder.close()
    assert recorder.frames_written == frames and recorder.errors == 0


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recording")
    record(folder)
    return folder


def read_log(path) -> list[dict]:
    return list(csv.DictReader(line for line in path.read_text().splitlines() if not line.startswith("#")))


def test_a_hover_over_the_deck_is_tracked_and_logged_frame_by_frame(recording, tmp_path):
    flight_log = FlightLog(tmp_path / "log")
    summary = replay_recording(recording, load_config("default"), flight_log, started=datetime(2024, 5, 17))
    assert summary.frames == FRAMES and summary.detections >= FRAMES - 1 and summary.skipped == 0
    assert summary.initial_state == State.RELOCALIZING
    assert summary.states == (State.RELOCALIZING, State.TRACKING)
    assert summary.changes[0].t == T0 and "seen" in summary.changes[0].why
    assert summary.velocity_commands == FRAMES and summary.requests == ()
    assert (summary.first_t, summary.last_t) == (T0, T0 + (FRAMES - 1) / RATE_HZ)

    assert flight_log.errors == 0 and flight_log.rows_written == FRAMES
    assert flight_log.path.name == "flight-0001-20240517-000000.csv"
    rows = read_log(flight_log.path)
    assert [float(r["t"]) for r in rows] == pytest.approx([T0 + k / RATE_HZ for k in range(FRAMES)], abs=1e-6)
    assert all(r["state"] == "TRACKING" for r in rows)
    for r in rows:
        assert float(r["error_x"]) == pytest.approx(OFFSET_LEVEL[0], abs=0.1)
        assert float(r["error_y"]) == pytest.approx(OFFSET_LEVEL[1], abs=0.1)
        assert float(r["height_m"]) == pytest.approx(HEIGHT_M, abs=0.01)
    # Towards the deck: the PI pushes forward and right.
    assert float(rows[-1]["cmd_v_fwd"]) > 0 and float(rows[-1]["cmd_v_right"]) > 0


@pytest.mark.parametrize("telemetry, state", [
    (Telemetry(armed=True, landed_state=LANDED_IN_AIR), State.RELOCALIZING),
    (Telemetry(armed=True, landed_state=0, alt_above_home_m=4.0), State.RELOCALIZING),    # state not known yet
    (Telemetry(armed=True, landed_state=0, alt_above_home_m=0.1), State.LANDED),
    (Telemetry(armed=True, landed_state=0), State.LANDED),
    (Telemetry(armed=True, landed_state=LANDED_ON_GROUND), State.LANDED),
    (Telemetry(armed=False, landed_state=LANDED_IN_AIR), State.LANDED),
])
def test_the_initial_state_follows_the_first_telemetry(telemetry, state):
    assert initial_state(telemetry) == state


def test_a_recording_on_the_ground_stays_landed_without_signals(tmp_path):
    on_deck = lambda k: hover_telemetry(k, armed=False, landed_state=LANDED_ON_GROUND)    # noqa: E731
    record(tmp_path / "rec", on_deck, frames=3)
    summary = replay_recording(tmp_path / "rec", load_config("default"))
    assert summary.states == (State.LANDED,) and summary.velocity_commands == 0 and summary.frames == 3


def test_a_deck_out_of_view_for_longer_than_the_loss_timeout_starts_a_relocalization(tmp_path):
    # At 8 Hz the times are exact in binary: last seen at t0 + 0.25 s, not seen for exactly 0.5 s at t0 + 0.75 s.
    record(tmp_path / "rec", frames=9, rate_hz=8.0, deck_in_view=lambda k: k < 3)
    summary = replay_recording(tmp_path / "rec", load_config("default"))
    assert summary.detections == 3
    assert [(c.before, c.after) for c in summary.changes] == [(State.RELOCALIZING, State.TRACKING),
                                                              (State.TRACKING, State.RELOCALIZING)]
    assert summary.changes[1].t == T0 + 0.875 and "not seen" in summary.changes[1].why


def test_the_command_replays_into_the_recording_and_prints_the_summary(recording, capsys):
    assert main(["replay", str(recording)]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert not err
    assert lines[0].startswith(f"t {T0:.3f}  starting in RELOCALIZING")
    assert lines[1].startswith(f"t {T0:.3f}  RELOCALIZING -> TRACKING")
    logs = sorted((recording / "replay").glob("flight-*.csv"))
    assert len(logs) == 1 and len(read_log(logs[0])) == FRAMES
    assert lines[-1].startswith(f"{FRAMES} frames replayed") and f"{FRAMES} rows written to {logs[0]}" in lines[-1]


def test_a_missing_folder_is_one_line_and_exit_1(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nowhere")]) == 1
    out, err = capsys.readouterr()
    assert not out
    assert err.splitlines() == [f"companion replay: {tmp_path / 'nowhere'} is not a recording: no such folder"]
    assert not (tmp_path / "nowhere").exists()


def test_a_folder_that_is_not_a_recording_is_one_line_and_exit_1(tmp_path, capsys):
    assert main(["replay", str(tmp_path)]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "not a recording" in err[0] and INDEX_NAME in err[0]


def test_unreadable_entries_are_skipped_replayed_around_and_exit_1(recording, tmp_path, capsys):
    damaged = tmp_path / "rec"
    shutil.copytree(recording, damaged, ignore=shutil.ignore_patterns("replay"))
    (damaged / "frames" / "00000003.png").unlink()
    with open(damaged / INDEX_NAME, "a") as index:
        index.write('{"seq": 20, "t": 1')                   # cut short by a crash
    assert main(["replay", str(damaged), "--log-dir", str(tmp_path / "log")]) == 1
    out, err = capsys.readouterr()
    assert f"{FRAMES - 1} frames replayed" in out
    err = err.splitlines()
    assert len(err) == 1 and "2 unreadable entries skipped" in err[0] and "line 4: cannot read" in err[0]
    assert len(read_log(next((tmp_path / "log").glob("flight-*.csv")))) == FRAMES - 1


def test_a_recording_without_readable_frames_is_one_line_and_exit_1(tmp_path, capsys):
    Recorder(tmp_path).close()
    with pytest.raises(RecordingError, match="no readable frames"):
        replay_recording(tmp_path, load_config("default"))
    assert main(["replay", str(tmp_path)]) == 1
    assert len(capsys.readouterr().err.splitlines()) == 1


def test_a_log_folder_that_cannot_be_written_is_one_line_and_exit_1(recording, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["replay", str(recording), "--log-dir", str(tmp_path / "file")]) == 1
    out, err = capsys.readouterr()
    err = err.splitlines()
    assert not out and len(err) == 1 and "cannot write the flight log" in err[0] and "--log-dir" in err[0]


def test_a_bad_config_is_exit_2(recording, capsys):
    assert main(["replay", str(recording), "--config", "no-such-config"]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1

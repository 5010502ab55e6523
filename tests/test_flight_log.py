import csv
import json
import math
import os
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from companion.camera import T_SIM, Frame
from companion.core.detection import Detection
from companion.flight_log import (
    COLUMNS, INDEX_NAME, FlightLog, Recorder, RecordingError, read_recording,
)
from companion.core.height import HeightEstimate
from companion.core.measurement import Measurement
from companion.core.mission import State, Transition
from companion.core.requests import Arm, SetMode
from companion.core.pipeline import Command, Telemetry
from companion.core.prediction import PlatformEstimate

START = datetime(2024, 5, 17, 14, 3, 9)


def command(t: float = 12.5, seen: bool = True) -> Command:
    detection = Detection((320.0, 240.0), ((300.0, 220.0),) * 4, 1600.0, 0.93, False, "contours") if seen else None
    return Command(
        t=t, state=State.TRACKING, v_level=(0.4, -0.2, 0.05),
        requests=(SetMode("GUIDED"), Arm()), events=(Transition(State.RELOCALIZING, State.TRACKING, "acquired"),),
        detection=detection,
        measurement=Measurement(t, (0.31, -0.12, 2.9), (10.3, 4.1)) if seen else None,
        estimate=PlatformEstimate(t, (10.3, 4.1), (1.0, 0.0), ((10.3, 4.1), (10.4, 4.1)), (10.4, 4.1)),
        error_level=(0.35, -0.1), height=HeightEstimate(2.9, "deck"),
    )


TELEMETRY = Telemetry(roll=0.01, pitch=-0.02, yaw=1.5, p_local=(10.0, 4.2, -3.0), v_local=(1.0, 0.0, 0.0),
                      range_m=2.95, range_age_s=0.02, alt_above_home_m=2.9, armed=True, mode="GUIDED", landed_state=2)


def read_rows(path):
    lines = path.read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    rows = list(csv.DictReader(line for line in lines if not line.startswith("#")))
    return comments, rows


def test_rows_are_written_and_parse_back(tmp_path):
    log = FlightLog(tmp_path / "logs", 100_000, 1_000_000, clock_name="autopilot")
    path = log.start_flight(START)
    assert path.name == "flight-0001-20240517-140309.csv"
    log.write(command(12.5), TELEMETRY)
    log.write(command(12.52, seen=False), Telemetry())
    log.end_flight()
    comments, rows = read_rows(path)
    assert len(comments) == 1 and "autopilot" in comments[0] and "2024-05-17T14:03:09" in comments[0]
    assert list(rows[0]) == list(COLUMNS)
    r = rows[0]
    assert float(r["t"]) == 12.5 and r["state"] == "TRACKING"
    assert (float(r["error_x"]), float(r["error_y"])) == (0.35, -0.1)
    assert (float(r["target_x"]), float(r["target_y"])) == (10.4, 4.1)
    assert [float(r[k]) for k in ("p_level_x", "p_level_y", "p_level_z")] == [0.31, -0.12, 2.9]
    assert r["detected"] == "1" and float(r["confidence"]) == 0.93
    assert float(r["height_m"]) == 2.9 and r["height_source"] == "deck"
    assert [float(r[k]) for k in ("cmd_v_fwd", "cmd_v_right", "cmd_v_down")] == [0.4, -0.2, 0.05]
    assert r["requests"] == "set_mode=GUIDED;arm" and r["events"] == "RELOCALIZING -> TRACKING: acquired"
    assert [float(r[k]) for k in ("uav_n", "uav_e", "uav_d")] == [10.0, 4.2, -3.0]
    assert [float(r[k]) for k in ("roll", "pitch", "yaw", "range_m")] == [0.01, -0.02, 1.5, 2.95]
    assert (r["landed_state"], r["armed"], r["mode"]) == ("2", "1", "GUIDED")
    empty = rows[1]
    assert empty["detected"] == "0" and empty["confidence"] == "" and empty["p_level_x"] == ""
    assert empty["uav_n"] == "" and empty["range_m"] == "" and empty["armed"] == "0"
    assert log.rows_written == 2 and log.errors == 0


def test_a_flight_stops_at_its_cap_with_a_final_line(tmp_path):
    cap = 4096
    log = FlightLog(tmp_path, cap, 100_000)
    path = log.start_flight(START)
    for k in range(200):
        log.write(command(k * 0.02), TELEMETRY)
    log.end_flight()
    assert log.truncated
    assert path.stat().st_size <= cap
    text = path.read_text()
    assert text.splitlines()[-1].startswith("# truncated")
    comments, rows = read_rows(path)
    assert len(rows) == log.rows_written and 5 < log.rows_written < 200
    assert log.rows_written + log.rows_dropped == 200
    assert float(rows[-1]["t"]) == pytest.approx((log.rows_written - 1) * 0.02)


def test_oldest_flights_are_deleted_to_fit_the_total(tmp_path):
    per_flight, total = 2048, 5000
    log = FlightLog(tmp_path, per_flight, total)
    other = tmp_path / "notes.txt"
    other.write_text("not ours")
    paths = []
    for n in range(5):
        # A wall clock that went backwards (no RTC) must not make the newest file look oldest.
        paths.append(log.start_flight(datetime(2030 - n, 1, 1)))
        for k in range(100):
            log.write(command(k * 0.02), TELEMETRY)
        log.end_flight()
    kept = sorted(p.name for p in tmp_path.glob("flight-*.csv"))
    assert kept == [p.name for p in paths[-2:]]
    assert sum(p.stat().st_size for p in tmp_path.glob("flight-*.csv")) <= total
    assert log.deleted_files == 3 and other.exists()
    assert paths[-1].name.startswith("flight-0005-2026")


def test_a_folder_that_is_a_file_is_counted_not_raised(tmp_path):
    not_a_folder = tmp_path / "logs"
    not_a_folder.write_text("a file")
    log = FlightLog(not_a_folder, 4096, 100_000)
    assert log.start_flight(START) is None
    log.write(command(), TELEMETRY)
    log.write(command(), TELEMETRY)
    assert log.errors == 3 and log.rows_written == 0 and log.last_error


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_counted_not_raised(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        log = FlightLog(folder, 4096, 100_000)
        assert log.start_flight(START) is None
        log.write(command(), TELEMETRY)
        assert log.errors == 2 and "ermission" in log.last_error
    finally:
        folder.chmod(0o700)


def test_a_write_that_fails_mid_flight_is_counted_not_raised(tmp_path):
    log = FlightLog(tmp_path, 100_000, 1_000_000)
    log.start_flight(START)
    log.write(command(), TELEMETRY)

    class FullDisk:
        def write(self, data):
            raise OSError(28, "No space left on device")

        def close(self):
            pass

    log._file = FullDisk()
    log.write(command(), TELEMETRY)
    log.write(command(), TELEMETRY)
    assert log.rows_written == 1 and log.errors == 2 and "No space" in log.last_error


def test_caps_are_checked():
    with pytest.raises(ValueError, match="max_bytes_per_flight"):
        FlightLog("x", 10, 100_000)
    with pytest.raises(ValueError, match="max_total_bytes"):
        FlightLog("x", 4096, 1000)


# -- recordings -------------------------------------------------------------------------------------------------
def frame(seq: int) -> Frame:
    rng = np.random.default_rng(seq)
    return Frame(seq, 100.0 + seq / 30, rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), T_SIM)


def test_a_recording_comes_back_in_order(tmp_path):
    recorder = Recorder(tmp_path / "rec", 10_000_000)
    telemetry = [TELEMETRY, Telemetry(), Telemetry(yaw=-3.0, p_local=(1.0, 2.0, 3.0), range_age_s=0.5)]
    for seq, tel in enumerate(telemetry):
        recorder.write(frame(seq), tel)
    recorder.close()
    replay = list(read_recording(tmp_path / "rec"))
    assert [t for t, _, _ in replay] == [frame(k).t for k in range(3)]
    for seq, (t, got, tel) in enumerate(replay):
        want = frame(seq)
        assert got.seq == seq and got.t == t and got.t_source == T_SIM
        np.testing.assert_array_equal(got.image, want.image)       # PNG is lossless
        assert tel == telemetry[seq]
    assert math.isinf(replay[1][2].range_age_s)
    assert recorder.frames_written == 3 and recorder.errors == 0


def test_a_recording_stops_at_its_cap(tmp_path):
    recorder = Recorder(tmp_path, 40_000)      # random 64x48 frames are ~9 kB of PNG each
    for seq in range(20):
        recorder.write(frame(seq), TELEMETRY)
    recorder.close()
    on_disk = sum(p.stat().st_size for p in tmp_path.rglob("*") if p.is_file())
    assert recorder.truncated and on_disk <= 40_000
    assert recorder.frames_written + recorder.frames_dropped == 20 and recorder.frames_written >= 2
    last = (tmp_path / INDEX_NAME).read_text().splitlines()[-1]
    assert json.loads(last)["truncated"] is True
    assert [f.seq for _, f, _ in read_recording(tmp_path)] == list(range(recorder.frames_written))


def test_a_damaged_recording_skips_what_it_cannot_read(tmp_path):
    recorder = Recorder(tmp_path, 10_000_000)
    for seq in range(3):
        recorder.write(frame(seq), TELEMETRY)
    recorder.close()
    (tmp_path / "frames" / "00000001.png").unlink()
    with open(tmp_path / INDEX_NAME, "a") as index:
        index.write('{"seq": 3, "t": 1')           # cut short by a crash
    assert [f.seq for _, f, _ in read_recording(tmp_path)] == [0, 2]


def test_recording_folders_are_checked_up_front(tmp_path):
    Recorder(tmp_path / "rec", 1000).close()
    with pytest.raises(RecordingError, match="already holds a recording"):
        Recorder(tmp_path / "rec", 1000)
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecordingError, match="cannot record"):
        Recorder(tmp_path / "file", 1000)
    with pytest.raises(RecordingError, match="not a recording"):
        list(read_recording(tmp_path / "nowhere"))


# A flight log written by its own process, which says on stdout which row it has just written.
_WRITER = """
import sys
from datetime import datetime
from companion.flight_log import FlightLog
from tests.test_flight_log import TELEMETRY, command
log = FlightLog(sys.argv[1], 10_000_000, 100_000_000)
print(log.start_flight(datetime(2024, 5, 17)), flush=True)
i = 0
while True:
    i += 1
    log.write(command(i / 60.0), TELEMETRY)
    print(i, flush=True)
"""


def test_kill_9_loses_no_row_the_log_had_written(tmp_path):
    # At 60 rows a second (a frame each), a policy that kept rows in a buffer (Python's 8 KB is about 30 of
    # them) would lose up to half a second of rows here; the log flushes each row to the OS, which keeps it
    # when the process is killed.
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        path = Path(proc.stdout.readline().strip())
        for _ in range(200):
            written = int(proc.stdout.readline())
    finally:
        proc.kill()
        proc.wait(5)
    _, rows = read_rows(path)
    assert len(rows) >= written and float(rows[written - 1]["t"]) == pytest.approx(written / 60.0)

import asyncio
import time

import cv2
import numpy as np
import pytest

from companion import camera
from companion.camera import (
    DEVICE, FILE, GSTREAMER, SIM, T_ARRIVAL, T_SIM, URL, CameraError, CameraReader, CameraSourceConfig,
    parse_camera_source,
)
from sitl_mock.wire.frame_stream import FrameServer


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10.0))


def image(seq: int, shape=(48, 64, 3)) -> np.ndarray:
    img = np.full(shape, seq % 256, np.uint8)
    img[0, :] = (np.arange(shape[1]) % 256)[:, None] if len(shape) == 3 else np.arange(shape[1]) % 256
    return img


# -- parsing --------------------------------------------------------------------------------------------
def test_parse_sim_device_url(tmp_path):
    assert parse_camera_source() == camera.CameraSpec(SIM, host="127.0.0.1", port=5600)
    assert parse_camera_source("sim") == parse_camera_source("sim:127.0.0.1:5600")
    assert parse_camera_source(" sim:localhost:6000 ") == camera.CameraSpec(SIM, host="localhost", port=6000)
    assert parse_camera_source("0") == camera.CameraSpec(DEVICE, target=0)
    assert parse_camera_source("/dev/video2") == camera.CameraSpec(DEVICE, target="/dev/video2")
    for url in ("rtsp://10.0.0.2:8554/cam", "http://cam.local/mjpg", "https://cam/x.mjpg"):
        assert parse_camera_source(url) == camera.CameraSpec(URL, target=url)
    assert str(parse_camera_source("sim:h:1")) == "sim:h:1"


def test_parse_files(tmp_path):
    video = tmp_path / "flight.avi"
    video.write_bytes(b"x")
    assert parse_camera_source(str(video)) == camera.CameraSpec(FILE, target=str(video))
    pattern = str(tmp_path / "img_%04d.png")
    assert parse_camera_source(pattern) == camera.CameraSpec(FILE, target=pattern)


@pytest.mark.parametrize("text", [
    "", "  ", "sim:", "sim:host", "sim:host:0", "sim:host:70000", "sim::5600", "sim:a b:1", "-1", "webcam",
    "ftp://host/x", "rtsp://", "/no/such/file.avi", "/no/such/dir/img_%03d.png", "gst:",
])
def test_parse_rejects_with_the_accepted_forms(text):
    with pytest.raises(CameraError) as err:
        parse_camera_source(text)
    message = str(err.value)
    assert "\n" not in message
    assert "sim:HOST:PORT" in message and "rtsp://" in message


def test_gstreamer_only_with_an_opencv_that_has_it(monkeypatch):
    monkeypatch.setattr(camera, "opencv_has_gstreamer", lambda: False)
    with pytest.raises(CameraError, match="GStreamer"):
        parse_camera_source("gst:videotestsrc ! appsink")
    monkeypatch.setattr(camera, "opencv_has_gstreamer", lambda: True)
    assert parse_camera_source("gst:videotestsrc ! appsink") == camera.CameraSpec(GSTREAMER, target="videotestsrc ! appsink")
    with pytest.raises(CameraError, match="appsink"):
        parse_camera_source("gst:videotestsrc ! autovideosink")


def test_config_validation():
    with pytest.raises(ValueError, match="width"):
        CameraSourceConfig(width=0)
    with pytest.raises(ValueError, match="latency_s"):
        CameraSourceConfig(latency_s=-0.1)
    with pytest.raises(ValueError, match="reconnect_s"):
        CameraSourceConfig(reconnect_s=0)


def test_a_real_camera_needs_a_clock(tmp_path):
    video = tmp_path / "v.avi"
    video.write_bytes(b"x")
    with pytest.raises(CameraError, match="clock"):
        CameraReader(CameraSourceConfig(source=str(video)))


# -- the simulator's stream -------------------------------------------------------------------------------------
class Sim:
    """A FrameServer driven from the event loop: polled every millisecond, publishing on request."""

    def __init__(self, port: int = 0):
        self.server = FrameServer("127.0.0.1", port)
        self.port = self.server.address[1]
        self.seq = 0
        self._task = asyncio.create_task(self._poll())

    async def _poll(self):
        while True:
            self.server.poll()
            await asyncio.sleep(0.001)

    async def wait_for_client(self):
        while self.server.client_count == 0:
            await asyncio.sleep(0.001)

    def publish(self, t_s: float, shape=(48, 64, 3)) -> int:
        seq = self.seq
        self.server.publish(seq, t_s, image(seq, shape))
        self.seq += 1
        return seq

    def close(self):
        self._task.cancel()
        self.server.close()


def sim_reader(sim: Sim, **kwargs) -> CameraReader:
    return CameraReader(CameraSourceConfig(source=f"sim:127.0.0.1:{sim.port}", **kwargs))


def test_sim_frames_arrive_with_their_seq_and_time():
    async def main():
        sim = Sim()
        reader = sim_reader(sim)
        await reader.start()
        await sim.wait_for_client()
        got = []
        for k in range(5):
            sim.publish(1.25 + k * 0.02, shape=(480, 640, 3))
            frame = await reader.next_frame(got[-1].seq if got else None, timeout_s=2.0)
            got.append(frame)
        reader.stop()
        sim.close()
        return reader, got

    reader, got = run(main())
    assert [f.seq for f in got] == [0, 1, 2, 3, 4]
    assert [f.t for f in got] == pytest.approx([1.25 + k * 0.02 for k in range(5)], abs=1e-6)
    assert all(f.t_source == T_SIM for f in got)
    np.testing.assert_array_equal(got[3].image, image(3, (480, 640, 3)))
    assert got[0].image.dtype == np.uint8 and got[0].image.shape == (480, 640, 3)
    assert reader.received == 5 and reader.dropped == 0 and reader.skipped == 0 and reader.errors == 0


def test_grey_sim_frames_become_bgr():
    async def main():
        sim = Sim()
        reader = sim_reader(sim)
        await reader.start()
        await sim.wait_for_client()
        sim.publish(0.5, shape=(48, 64))
        frame = await reader.next_frame(timeout_s=2.0)
        reader.stop()
        sim.close()
        return frame

    frame = run(main())
    assert frame.image.shape == (48, 64, 3)
    np.testing.assert_array_equal(frame.image[..., 1], image(0, (48, 64)))


def test_a_slow_consumer_gets_the_newest_frame_and_the_rest_are_counted_dropped():
    async def main():
        sim = Sim()
        reader = sim_reader(sim)
        await reader.start()
        await sim.wait_for_client()
        for k in range(10):
            sim.publish(k * 0.01)
            await asyncio.sleep(0.01)           # the consumer takes nothing meanwhile
        while reader.received + reader.skipped < 10:
            await asyncio.sleep(0.005)
        frame = await reader.next_frame(timeout_s=1.0)
        again = await reader.next_frame(frame.seq, timeout_s=0.05)
        reader.stop()
        sim.close()
        return reader, frame, again

    reader, frame, again = run(main())
    assert frame.seq == 9
    assert reader.latest() is frame
    assert reader.dropped == reader.received - 1 and reader.dropped >= 1
    assert again is None                        # nothing newer than the one already taken


def test_reconnects_after_the_simulator_restarts():
    async def main():
        sim = Sim()
        port = sim.port
        reader = sim_reader(sim, reconnect_s=0.02)
        await reader.start()
        await sim.wait_for_client()
        for _ in range(3):
            sim.publish(1.0 + sim.seq * 0.1)
        first = None
        while first is None or first.seq != 2:
            first = await reader.next_frame(first.seq if first else None, timeout_s=2.0)
        sim.close()
        await asyncio.sleep(0.1)                # the reader notices the close and retries, failing
        sim = Sim(port)                         # a new simulator counts from 0 again
        await asyncio.wait_for(sim.wait_for_client(), 3.0)
        sim.publish(5.0)
        after = await reader.next_frame(first.seq, timeout_s=2.0)
        reader.stop()
        sim.close()
        return reader, after

    reader, after = run(main())
    assert after.seq == 0 and after.t == pytest.approx(5.0)
    assert reader.reconnects == 1
    assert reader.errors >= 1 and reader.last_error


def test_a_stream_that_was_delivering_is_reconnected_at_once_after_it_drops_and_a_failing_one_backs_off():
    # The faults table's "camera disconnects": the simulator drops its consumers. Waiting reconnect_s (1 s by
    # default) would lose the deck for longer than the mission's 0.5 s and start a re-localization.
    async def main():
        sim = Sim()
        reader = sim_reader(sim, reconnect_s=5.0)
        await reader.start()
        await sim.wait_for_client()
        first = None
        while first is None:
            sim.publish(1.0)
            first = await reader.next_frame(timeout_s=0.05)
        sim.server.drop_clients()
        t0 = time.monotonic()
        while reader.reconnects < 1 and time.monotonic() - t0 < 4.0:
            await asyncio.sleep(0.005)
        reconnect_s = time.monotonic() - t0
        second = None
        while second is None:
            sim.publish(2.0)
            second = await reader.next_frame(first.seq, timeout_s=0.05)
        # Now a simulator that is gone: the immediate attempt fails, the next waits reconnect_s.
        port, errors_before = sim.port, reader.errors
        sim.close()
        await asyncio.sleep(0.5)
        errors_soon = reader.errors - errors_before
        again = Sim(port)
        await asyncio.sleep(1.0)
        reconnects_within_1_s = reader.reconnects
        reader.stop()
        again.close()
        return reconnect_s, errors_soon, reconnects_within_1_s

    reconnect_s, errors_soon, reconnects_within_1_s = run(main())
    assert reconnect_s < 1.0                  # not the 5 s of reconnect_s
    assert errors_soon == 2                   # the stream's end and the immediate attempt that failed
    assert reconnects_within_1_s == 1         # backing off: no reconnect in the 1.5 s after, of a 5 s wait


def test_frozen_for_s_grows_when_the_simulator_stops_publishing():
    async def main():
        sim = Sim()
        reader = sim_reader(sim)
        t0 = time.monotonic()
        sim_time = lambda: time.monotonic() - t0     # the simulation runs at real time here
        assert reader.frozen_for_s(sim_time()) == float("inf")
        await reader.start()
        await sim.wait_for_client()
        sim.publish(sim_time())
        await reader.next_frame(timeout_s=2.0)
        fresh = reader.frozen_for_s(sim_time())
        await asyncio.sleep(0.2)
        stale = reader.frozen_for_s(sim_time())
        reader.stop()
        sim.close()
        return fresh, stale

    fresh, stale = run(main())
    assert fresh < 0.1
    assert stale >= 0.2


def test_start_fails_with_one_line_when_nothing_listens():
    async def main():
        server = FrameServer("127.0.0.1", 0)
        port = server.address[1]
        server.close()
        reader = CameraReader(CameraSourceConfig(source=f"sim:127.0.0.1:{port}", reconnect_s=0.02))
        with pytest.raises(CameraError, match=f"sim:127.0.0.1:{port}") as err:
            await reader.start(timeout_s=0.1)
        assert "\n" not in str(err.value)

    run(main())


def test_a_corrupt_stream_is_counted_and_reconnected():
    async def main():
        connections = []

        async def serve(reader, writer):
            connections.append(writer)
            writer.write(b"JUNKJUNKJUNKJUNKJUNKJUNKJUNKJU")
            await writer.drain()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        reader = CameraReader(CameraSourceConfig(source=f"sim:127.0.0.1:{port}", reconnect_s=0.02))
        await reader.start()
        while reader.reconnects < 1:
            await asyncio.sleep(0.005)
        reader.stop()
        for w in connections:
            w.close()
        server.close()
        return reader

    reader = run(main())
    assert reader.errors >= 1 and "magic" in reader.last_error
    assert reader.received == 0


# -- a video file, stamped by an injected clock ---------------------------------------------------------------
def write_video(path, n: int, fps: float = 50.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((48, 64, 3), 20 * k, np.uint8))
    writer.release()


class FakeClock:
    """The autopilot's timeline, far from the wall clock's."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        self.t += 0.5
        return self.t


def test_a_file_is_played_at_its_rate_and_stamped_by_the_clock(tmp_path):
    video = tmp_path / "flight.avi"
    write_video(video, 5)
    clock = FakeClock()

    async def main():
        reader = CameraReader(CameraSourceConfig(source=str(video), latency_s=0.1), clock=clock)
        await reader.start()
        frames = []
        frame = None
        while True:
            frame = await reader.next_frame(frame.seq if frame else None, timeout_s=2.0)
            if frame is None:
                break
            frames.append(frame)
        reader.stop()
        return reader, frames

    reader, frames = run(main())
    assert reader.finished
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]       # 50 fps is slow enough for this consumer
    assert reader.dropped == 0 and reader.received == 5
    # Each frame took one reading of the clock: 1000.5, 1001.0, ... minus the latency and the
    # (sub-millisecond) wait between grabbing it and stamping it.
    for k, f in enumerate(frames):
        assert f.t_source == T_ARRIVAL
        assert f.t == pytest.approx(1000.0 + 0.5 * (k + 1) - 0.1, abs=0.02)
        assert f.image.shape == (48, 64, 3) and abs(float(f.image.mean()) - 20 * k) < 3
    assert reader.frozen_for_s(clock.t + 0.3) == pytest.approx(0.3, abs=0.02)


def test_a_clock_that_cannot_tell_the_time_leaves_frames_unstamped(tmp_path):
    video = tmp_path / "flight.avi"
    write_video(video, 3)

    def no_time() -> float:
        raise RuntimeError("autopilot time not known yet")

    async def main():
        reader = CameraReader(CameraSourceConfig(source=str(video)), clock=no_time)
        await reader.start()
        frame = await reader.next_frame(timeout_s=2.0)
        reader.stop()
        return reader, frame

    reader, frame = run(main())
    assert frame is None and reader.finished
    assert reader.received == 3 and reader.unstamped == 3


def test_a_file_that_is_not_a_video_fails_to_start_with_one_line(tmp_path):
    bogus = tmp_path / "notes.avi"
    bogus.write_text("not a video")

    async def main():
        reader = CameraReader(CameraSourceConfig(source=str(bogus)), clock=FakeClock())
        with pytest.raises(CameraError, match="cannot open camera") as err:
            await reader.start(timeout_s=1.0)
        assert "\n" not in str(err.value)

    run(main())

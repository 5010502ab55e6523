import socket
import threading
import time

import numpy as np
import pytest

from sitl_mock.wire.frame_stream import (
    HEADER_LEN,
    FrameClient,
    FrameHeader,
    FrameServer,
    FrameStreamClosed,
    FrameStreamError,
    decode_header,
    encode_header,
)


def _frame(seq: int, shape=(480, 640, 3)) -> np.ndarray:
    """A frame whose content identifies it, with a gradient so byte order mistakes show."""
    img = np.empty(shape, np.uint8)
    img[...] = seq % 256
    img[0, :, ...] = (np.arange(shape[1]) % 256)[:, None] if len(shape) == 3 else np.arange(shape[1]) % 256
    return img


def _wait_for_clients(server: FrameServer, n: int, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while server.client_count < n:
        assert time.monotonic() < deadline, "clients were not accepted"
        server.poll()
        time.sleep(0.001)


def _read_while_polling(server: FrameServer, client: FrameClient, n: int = 1, publish=None) -> list:
    """Read n frames in a thread while this thread keeps the server flushing (and optionally publishing)."""
    frames = []
    reader = threading.Thread(target=lambda: frames.extend(client.read() for _ in range(n)))
    reader.start()
    deadline = time.monotonic() + 5.0
    while reader.is_alive():
        assert time.monotonic() < deadline, "frames did not arrive"
        if publish is not None:
            publish()
        server.poll()
        time.sleep(0.0005)
    assert len(frames) == n
    return frames


@pytest.fixture
def server():
    with FrameServer("127.0.0.1", 0) as s:
        yield s


def test_header_round_trip():
    h = FrameHeader(seq=4_000_000_000, t_sim_us=2**40 + 7, width=640, height=480, channels=3, payload_len=921_600)
    data = encode_header(h)
    assert len(data) == HEADER_LEN == 30
    assert data[:4] == b"MPLF"
    assert decode_header(data) == h


def test_header_layout_is_little_endian_and_fixed():
    data = encode_header(FrameHeader(seq=1, t_sim_us=2, width=3, height=4, channels=3, payload_len=36))
    assert data == (
        b"MPLF" + (1).to_bytes(2, "little") + (30).to_bytes(2, "little") + (1).to_bytes(4, "little")
        + (2).to_bytes(8, "little") + (3).to_bytes(2, "little") + (4).to_bytes(2, "little")
        + bytes([3, 0]) + (36).to_bytes(4, "little")
    )


def test_bad_magic_and_version_raise():
    good = encode_header(FrameHeader(seq=1, t_sim_us=0, width=2, height=2, channels=3, payload_len=12))
    with pytest.raises(FrameStreamError, match="magic"):
        decode_header(b"XXXX" + good[4:])
    with pytest.raises(FrameStreamError, match="version"):
        decode_header(good[:4] + (2).to_bytes(2, "little") + good[6:])
    with pytest.raises(FrameStreamError):
        decode_header(good[:10])


def test_frames_arrive_intact_with_seq_and_time(server):
    host, port = server.address
    assert port != 0
    with FrameClient(host, port, timeout=5.0) as client:
        _wait_for_clients(server, 1)
        for seq, t in ((7, 12.345678), (8, 12.362345)):
            img = _frame(seq)
            server.publish(seq, t, img)
            [(got_seq, got_t, got)] = _read_while_polling(server, client)
            assert got_seq == seq
            assert got_t == pytest.approx(t, abs=1e-6)
            np.testing.assert_array_equal(got, img)


def test_grey_frames_and_appended_header_fields_are_handled(server):
    """A reader must skip header bytes it does not know (header_len > 30)."""
    host, port = server.address
    listener = socket.create_server(("127.0.0.1", 0))
    img = _frame(3, shape=(4, 5))
    header = FrameHeader(seq=3, t_sim_us=1_500_000, width=5, height=4, channels=1, payload_len=20, header_len=38)

    def serve():
        conn, _ = listener.accept()
        conn.sendall(encode_header(header) + img.tobytes())
        conn.close()

    t = threading.Thread(target=serve)
    t.start()
    with FrameClient(*listener.getsockname()[:2]) as client:
        seq, t_s, got = client.read()
        assert (seq, t_s) == (3, 1.5)
        np.testing.assert_array_equal(got, img)
        with pytest.raises(FrameStreamClosed):
            client.read()
    t.join()
    listener.close()


def test_client_raises_on_bad_magic():
    listener = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = listener.accept()
        conn.sendall(b"GARBAGE!" * 8)
        conn.close()

    t = threading.Thread(target=serve)
    t.start()
    with FrameClient(*listener.getsockname()[:2]) as client:
        with pytest.raises(FrameStreamError, match="magic"):
            client.read()
    t.join()
    listener.close()


def test_two_clients_both_receive(server):
    host, port = server.address
    with FrameClient(host, port) as a, FrameClient(host, port) as b:
        _wait_for_clients(server, 2)
        img = _frame(42)
        server.publish(42, 1.0, img)
        for client in (a, b):
            [(seq, _, got)] = _read_while_polling(server, client)
            assert seq == 42
            np.testing.assert_array_equal(got, img)


def test_stalled_client_does_not_block_and_stream_stays_aligned(server):
    host, port = server.address
    stalled = FrameClient(host, port, timeout=5.0)
    _wait_for_clients(server, 1)
    n_frames = 200
    t0 = time.perf_counter()
    for seq in range(n_frames):
        server.publish(seq, seq / 60.0, _frame(seq))
        server.poll()
    elapsed_s = time.perf_counter() - t0
    assert elapsed_s < 2.0
    assert server.frames_dropped > 0
    assert server.frames_sent + server.frames_dropped == n_frames
    # Once it reads, it gets whole frames in order, never interleaved, while publishing goes on.
    next_seq = iter(range(n_frames, 10 * n_frames))

    def publish_next():
        seq = next(next_seq)
        server.publish(seq, seq / 60.0, _frame(seq))

    frames = _read_while_polling(server, stalled, n=5, publish=publish_next)
    seqs = [seq for seq, _, _ in frames]
    assert seqs == sorted(set(seqs))
    for seq, t_s, got in frames:
        assert t_s == pytest.approx(seq / 60.0, abs=1e-6)
        np.testing.assert_array_equal(got, _frame(seq))
    stalled.close()


def test_departed_client_is_removed(server):
    host, port = server.address
    client = FrameClient(host, port)
    _wait_for_clients(server, 1)
    client.close()
    deadline = time.monotonic() + 2.0
    while server.client_count:
        assert time.monotonic() < deadline
        server.poll()
        server.publish(0, 0.0, _frame(0, shape=(2, 2, 3)))
        time.sleep(0.001)

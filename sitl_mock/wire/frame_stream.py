"""Local transport of camera frames to another process, over TCP.

A raw 640x480 BGR frame (921,600 bytes) does not fit in a UDP datagram, so
frames go over a TCP stream. The simulator is the server; consumers connect
and only read (anything a consumer sends is read and discarded).

The wire format is `companion.frame_protocol`'s (its one definition, which
the companion's camera reads).

The default endpoint is 127.0.0.1:5600.
"""
from __future__ import annotations

import selectors
import socket
from dataclasses import dataclass

import numpy as np

from companion.frame_protocol import (DEFAULT_HOST, DEFAULT_PORT, ENCODING_RAW_U8, HEADER_LEN, FrameHeader,
                                     FrameStreamError, decode_header, encode_header)



class FrameStreamClosed(FrameStreamError):
    """The peer closed the connection."""


@dataclass
class _Client:
    sock: socket.socket
    pending: memoryview | None = None  # unsent tail of the frame in flight
    frames_sent: int = 0
    frames_dropped: int = 0


SEND_BUFFER_BYTES = 256 * 1024


class FrameServer:
    """Non-blocking TCP server that fans frames out to every connected consumer.

    Call poll() often (every simulation step): it accepts new consumers, notices
    departed ones and pushes out the rest of frames that did not fit in a
    consumer's socket buffer. publish() never blocks: a consumer still busy with
    an earlier frame simply misses the new one.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        self._selector = selectors.DefaultSelector()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        # Lets the simulator restart at once on the same port while old connections linger in TIME_WAIT.
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(8)
        self._listener.setblocking(False)
        self._selector.register(self._listener, selectors.EVENT_READ)
        self._clients: dict[socket.socket, _Client] = {}
        self._departed_sent = 0
        self._departed_dropped = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port); the port is the real one when 0 was asked for."""
        return self._listener.getsockname()[:2]

    @property
    def client_count(self) -> int:
        return len(self._clients)

    @property
    def frames_sent(self) -> int:
        """Frames started (and so eventually delivered whole) to consumers, summed over consumers."""
        return self._departed_sent + sum(c.frames_sent for c in self._clients.values())

    @property
    def frames_dropped(self) -> int:
        """Frames skipped because a consumer was still busy with an earlier one, summed over consumers."""
        return self._departed_dropped + sum(c.frames_dropped for c in self._clients.values())

    def poll(self) -> None:
        for key, events in self._selector.select(timeout=0):
            if key.fileobj is self._listener:
                self._accept()
                continue
            client = key.data
            if events & selectors.EVENT_READ:
                self._discard_input(client)
            if events & selectors.EVENT_WRITE and client.sock in self._clients:
                self._flush(client)

    def publish(self, seq: int, t_sim_s: float, frame: np.ndarray) -> None:
        """Queue one frame (H x W x 3 BGR or H x W grey, uint8) to every consumer that is ready for it."""
        if frame.dtype != np.uint8 or frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] not in (1, 3)):
            raise ValueError(f"expected an HxW or HxWx3 uint8 image, got {frame.dtype} {frame.shape}")
        if t_sim_s < 0.0:
            raise ValueError("t_sim_s must not be negative")
        height, width = frame.shape[:2]
        channels = 1 if frame.ndim == 2 else frame.shape[2]
        header = FrameHeader(
            seq=seq & 0xFFFFFFFF,
            t_sim_us=int(round(t_sim_s * 1e6)),
            width=width,
            height=height,
            channels=channels,
            payload_len=frame.size,
        )
        # One copy shared by all consumers; it must be a copy because a partly
        # sent frame outlives the caller's buffer.
        message = memoryview(b"".join((encode_header(header), np.ascontiguousarray(frame).data)))
        for client in list(self._clients.values()):
            if client.pending is not None:
                self._flush(client)
            if client.sock not in self._clients:
                continue
            if client.pending is not None:
                client.frames_dropped += 1
                continue
            self._start_frame(client, message)

    def drop_clients(self) -> None:
        """Close every consumer's connection (an injected disconnect); the listener stays, they may reconnect."""
        for client in list(self._clients.values()):
            self._drop_client(client)

    def close(self) -> None:
        self.drop_clients()
        self._selector.unregister(self._listener)
        self._listener.close()
        self._selector.close()

    def __enter__(self) -> FrameServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except BlockingIOError:
                return
            sock.setblocking(False)
            # Push the tail of each frame out immediately rather than waiting for ACKs.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # A small send buffer keeps frames queued here, where a slow consumer's are dropped, rather
            # than in the kernel, where several VGA frames would wait and reach it stale.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            client = _Client(sock)
            self._clients[sock] = client
            self._selector.register(sock, selectors.EVENT_READ, client)

    def _discard_input(self, client: _Client) -> None:
        try:
            data = client.sock.recv(4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client(client)

    def _start_frame(self, client: _Client, message: memoryview) -> None:
        try:
            n = client.sock.send(message)
        except BlockingIOError:
            n = 0
        except OSError:
            self._drop_client(client)
            return
        if n == 0:
            # Nothing went out, so skipping this frame keeps the stream aligned.
            client.frames_dropped += 1
            return
        client.frames_sent += 1
        if n < len(message):
            client.pending = message[n:]
            self._selector.modify(client.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)

    def _flush(self, client: _Client) -> None:
        try:
            n = client.sock.send(client.pending)
        except BlockingIOError:
            return
        except OSError:
            self._drop_client(client)
            return
        client.pending = client.pending[n:]
        if len(client.pending) == 0:
            client.pending = None
            self._selector.modify(client.sock, selectors.EVENT_READ, client)

    def _drop_client(self, client: _Client) -> None:
        self._departed_sent += client.frames_sent
        self._departed_dropped += client.frames_dropped
        del self._clients[client.sock]
        self._selector.unregister(client.sock)
        client.sock.close()


class FrameClient:
    """Blocking consumer of a frame stream."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout: float | None = 5.0):
        """timeout (s) applies to connecting and to each socket read; None waits forever."""
        self._sock = socket.create_connection((host, port), timeout=timeout)

    def read(self) -> tuple[int, float, np.ndarray]:
        """Next frame as (seq, t_sim_s, image); raises FrameStreamClosed on EOF, FrameStreamError on bad data,
        TimeoutError if nothing arrives within the timeout."""
        header = decode_header(self._recv_exact(HEADER_LEN))
        self._recv_exact(header.header_len - HEADER_LEN)
        if header.encoding != ENCODING_RAW_U8:
            raise FrameStreamError(f"unsupported encoding {header.encoding}")
        expected = header.width * header.height * header.channels
        if header.payload_len != expected:
            raise FrameStreamError(f"payload_len {header.payload_len} does not match {header.width}x{header.height}x{header.channels}")
        payload = self._recv_exact(header.payload_len)
        shape = (header.height, header.width) if header.channels == 1 else (header.height, header.width, header.channels)
        return header.seq, header.t_sim_us / 1e6, np.frombuffer(payload, np.uint8).reshape(shape)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> FrameClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _recv_exact(self, n: int) -> bytearray:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            k = self._sock.recv_into(view[got:])
            if k == 0:
                raise FrameStreamClosed(f"server closed the connection ({got} of {n} bytes read)")
            got += k
        return buf

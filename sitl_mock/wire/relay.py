"""A TCP relay that can fail as a radio link does: `silent()` throws the bytes away both ways while the
connection stays up (out of range), `frozen()` stops reading (the senders' buffers fill), `resume()` lets them
flow again. The tests' rig puts one between the companion and the mock; `sitl-mock demo --ardupilot
--link-outage-in-tracking` one between the companion and ArduCopter's SITL."""
from __future__ import annotations

import selectors
import socket
import threading
import time

BUFFER_BYTES = 256 * 1024


class Relay(threading.Thread):
    """TCP relay from a local port to target. silent(): bytes are read and thrown away both ways (the
    connection stays up, as over a radio that lost its link); frozen(): nothing is read any more (the
    sender's buffers fill). resume() restores the flow."""

    def __init__(self, target: tuple[str, int]):
        super().__init__(daemon=True)
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.mode = "flow"
        self._halt = threading.Event()
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self.start()

    def silent(self) -> None:
        self.mode = "silent"

    def frozen(self) -> None:
        self.mode = "frozen"

    def resume(self) -> None:
        self.mode = "flow"

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        self.listener.setblocking(False)
        sel.register(self.listener, selectors.EVENT_READ)
        peers: dict[socket.socket, socket.socket] = {}
        while not self._halt.is_set():
            if self.mode == "frozen":
                time.sleep(0.01)
                continue
            for key, _ in sel.select(0.01):
                sock = key.fileobj
                if sock is self.listener:
                    client, _ = self.listener.accept()
                    # Small buffers both ways, as the frame stream's own ends have: no stale frames queue here.
                    client.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
                    upstream = socket.socket()
                    upstream.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, BUFFER_BYTES)
                    try:
                        upstream.connect(self.target)
                    except OSError:              # the target is not up (yet): the client may try again
                        upstream.close()
                        client.close()
                        continue
                    for s in (client, upstream):
                        s.setblocking(True)
                        sel.register(s, selectors.EVENT_READ)
                    peers[client], peers[upstream] = upstream, client
                    self._pairs.append((client, upstream))
                    continue
                if sock not in peers:
                    continue                    # closed with its peer earlier in this batch of events
                try:
                    data = sock.recv(1 << 20)
                except OSError:
                    data = b""
                if not data:
                    other = peers.pop(sock)
                    peers.pop(other, None)
                    for s in (sock, other):
                        sel.unregister(s)
                        s.close()
                    continue
                if self.mode == "flow":
                    try:
                        peers[sock].sendall(data)
                    except OSError:
                        pass
        for a, b in self._pairs:
            a.close()
            b.close()
        self.listener.close()

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)

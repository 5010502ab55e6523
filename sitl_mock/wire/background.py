"""A loop that runs in the caller's thread or in a daemon thread of its own: the shape the real-time runner
and `attach` share. A subclass sets `thread_name`, implements `_loop(duration_s)` and an idempotent `close()`,
and calls `BackgroundLoop.__init__`."""
from __future__ import annotations

import logging
import threading

log = logging.getLogger(__name__)


class BackgroundLoop:
    thread_name = "loop"

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _loop(self, duration_s: float | None) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def start(self, duration_s: float | None = None):
        """Run in a background thread; returns self."""
        self._thread = threading.Thread(target=self._run_in_thread, args=(duration_s,), name=self.thread_name,
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the loop (from any thread), wait for it, close, and re-raise anything that broke it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"{self.thread_name} loop did not stop within {timeout_s} s")
        self.close()
        if self._error is not None:
            raise self._error

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run_in_thread(self, duration_s: float | None) -> None:
        try:
            self._loop(duration_s)
        except BaseException as exc:      # handed to stop(), which re-raises it in the caller
            self._error = exc
            log.exception("%s loop failed", self.thread_name)
        finally:
            self.close()

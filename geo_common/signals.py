"""SIGINT/SIGTERM as a request to stop at the next safe point: the long loops (training, a dataset's generation)
checkpoint there and exit, where the default handlers would lose everything since the last checkpoint."""
from __future__ import annotations

import signal
import threading
from typing import Any


class StopSignals:
    """While entered (in the main thread), SIGINT and SIGTERM set `received` to their number; the loop checks it at
    its safe points. A second signal raises KeyboardInterrupt at once: the way out when the safe point is far."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum

    @property
    def name(self) -> str:
        """'SIGINT' or 'SIGTERM' (only once one was received)."""
        assert self.received is not None, "no signal received yet"
        return signal.Signals(self.received).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

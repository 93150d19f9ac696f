"""Telemetry log (.tlog): every MAVLink packet in and out, as pymavlink's mavlogdump reads it.

Format: per packet, an 8-byte big-endian timestamp in microseconds since the epoch, then the raw
packet bytes. Writes are buffered and flushed by the bridge's thread, never by the 500 Hz loop.
Timestamps never decrease (a wall clock stepped back does not reorder the log). Records are
appended whole, in order, so that whatever reached the disk before a crash (SIGKILL, power) is
a prefix of the log: readable up to its last complete record, the rest one partial record at most.
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path


class TlogWriter:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb", buffering=1 << 16)
        self._lock = threading.Lock()
        self.packets = 0
        self._last_usec = 0

    def write(self, packet: bytes, stamp: float | None = None) -> None:
        usec = int((time.time() if stamp is None else stamp) * 1e6)
        with self._lock:
            if self._fh.closed:
                return
            usec = self._last_usec = max(usec, self._last_usec)
            self._fh.write(struct.pack(">Q", usec) + packet)
            self.packets += 1

    def flush(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.close()

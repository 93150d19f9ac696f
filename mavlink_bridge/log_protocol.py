"""MAVLink log download, as PX4's mavlink_log_handler.cpp: LOG_REQUEST_LIST -> LOG_ENTRY,
LOG_REQUEST_DATA -> LOG_DATA (90 bytes each), LOG_ERASE, LOG_REQUEST_END.

The logs are the ``.ulg`` files under the flight logger's directory (``<dir>/YYYY-MM-DD/HH_MM_SS.ulg``),
oldest first, with ids from 0 as PX4 numbers them; the file being written (the flight in progress)
is not listed, nor erased. A list is taken at LOG_REQUEST_LIST and kept until LOG_ERASE or
LOG_REQUEST_END, so ids stay stable while a ground station downloads.

Pacing: LOG_ENTRYs are answers (the link's answer budget, sent while it has tokens, so none is lost).
LOG_DATA is a stream, as in PX4 (which sends as much as the link's buffer takes): it has its own token
bucket per link, LOG_DATA_RATE packets per second (LOG_DATA_RATE * 90 B/s), and at most
LOG_DATA_PER_ITERATION per bridge iteration, so a download neither starves the other answers nor
holds the GIL for long. A new LOG_REQUEST_DATA replaces the transfer in progress, as in PX4; that
is how QGroundControl and MAVSDK re-request the gaps of a lossy link.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Protocol

from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.link import TokenBucket

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices, Link
    from mavlink_bridge.receiver import MessageHandler

#: LOG_DATA payload [bytes] (the message's data field).
LOG_DATA_SIZE = 90
#: LOG_DATA packets per second per link, in bursts of LOG_DATA_BURST: 450 kB/s on a link that
#: keeps up (loopback, a LAN); a radio link would want less.
LOG_DATA_RATE = 5000.0
LOG_DATA_BURST = 100
#: LOG_DATA sent per link per bridge iteration (bounds the GIL hold of one iteration).
LOG_DATA_PER_ITERATION = 100
#: LOG_ENTRYs sent per link per bridge iteration (a list is paced like a parameter list).
LOG_ENTRY_BATCH = 8
#: LOG_REQUEST_LIST's end meaning "to the last log".
LAST_LOG = 0xFFFF
LOG_SUFFIX = ".ulg"


class LogSource(Protocol):
    """What the flight logger offers: its directory and the file in progress (and, optionally, a
    ``news`` deque of items with ``severity`` and ``text``, sent as STATUSTEXTs)."""

    @property
    def log_dir(self) -> Path | None: ...

    @property
    def active_path(self) -> Path | None: ...


@dataclass(frozen=True)
class LogFile:
    path: Path
    size: int
    time_utc: int        # s since the epoch (the file's modification time)


def list_logs(log_dir: Path | None, exclude: Path | None = None) -> list[LogFile]:
    """The finished logs under ``log_dir``, oldest first (the names are dates and times)."""
    if log_dir is None or not log_dir.is_dir():
        return []
    logs = []
    for path in sorted(log_dir.rglob(f"*{LOG_SUFFIX}")):
        if exclude is not None and path == exclude:
            continue
        try:
            st = path.stat()
        except OSError:
            continue
        logs.append(LogFile(path, st.st_size, int(st.st_mtime)))
    return logs


@dataclass
class _Listing:
    next_id: int
    last_id: int


@dataclass
class _Transfer:
    log_id: int
    file: BinaryIO
    offset: int
    remaining: int
    sent_end: bool = False       # the closing short (or empty) LOG_DATA went out


class LogProtocol:
    """A bridge's log download (one list and one transfer per link, as PX4 has per instance)."""

    def __init__(self, module: BridgeServices, logs: LogSource | None = None) -> None:

        self.module = module
        self.logs = logs
        self._bucket_factory = lambda: TokenBucket(LOG_DATA_RATE, LOG_DATA_BURST)
        self.entries: list[LogFile] | None = None          # the list taken at LOG_REQUEST_LIST
        self._listings: dict[str, _Listing] = {}
        self._transfers: dict[str, _Transfer] = {}
        self._buckets: dict[str, object] = {}
        self._links: dict[str, Link] = {}

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_LOG_REQUEST_LIST: self.on_request_list,
            ML.MAVLINK_MSG_ID_LOG_REQUEST_DATA: self.on_request_data,
            ML.MAVLINK_MSG_ID_LOG_ERASE: self.on_erase,
            ML.MAVLINK_MSG_ID_LOG_REQUEST_END: self.on_request_end,
        }

    # -- requests ------------------------------------------------------------------------------
    def _scan(self) -> list[LogFile]:
        if self.logs is None:
            return []
        return list_logs(self.logs.log_dir, self.logs.active_path)

    def on_request_list(self, link, msg) -> None:
        if self.entries is None or msg.end - msg.start > len(self.entries):
            self.entries = self._scan()                   # a new request (PX4: not a re-request)
        count = len(self.entries)
        last = min(msg.end, count - 1) if count else 0
        self._links[link.config.name] = link
        self._listings[link.config.name] = _Listing(min(msg.start, last), last)

    def on_request_data(self, link, msg) -> None:
        if self.entries is None:
            self.entries = self._scan()
        name = link.config.name
        if not 0 <= msg.id < len(self.entries):
            self.module.counters["log_requests_rejected"] += 1
            self.module.statustext(f"log {msg.id} does not exist ({len(self.entries)} logs)",
                                   ML.MAV_SEVERITY_WARNING, link)
            return
        self._listings.pop(name, None)                    # PX4: a data request ends the listing
        entry = self.entries[msg.id]
        transfer = self._transfers.get(name)
        if transfer is None or transfer.log_id != msg.id:
            self._close(name)
            try:
                file = open(entry.path, "rb")  # noqa: SIM115 - closed at the end of the transfer
            except OSError as exc:
                self.module.counters["log_requests_rejected"] += 1
                self.module.statustext(f"log {msg.id}: {exc.strerror}", ML.MAV_SEVERITY_WARNING, link)
                return
            transfer = _Transfer(msg.id, file, 0, 0)
            self._transfers[name] = transfer
        transfer.offset = msg.ofs
        transfer.remaining = min(max(entry.size - msg.ofs, 0), msg.count)
        transfer.sent_end = False
        self._links[name] = link
        self._buckets.setdefault(name, self._bucket_factory())
        self.module.counters["log_data_requests"] += 1

    def on_erase(self, link, msg) -> None:
        for name in list(self._transfers):
            self._close(name)
        self._listings.clear()
        self.entries = None
        erased = 0
        for entry in self._scan():
            try:
                entry.path.unlink()
                erased += 1
            except OSError:
                self.module.counters["log_erase_errors"] += 1
        log_dir = self.logs.log_dir if self.logs is not None else None
        if log_dir is not None and log_dir.is_dir():
            for day in sorted(log_dir.iterdir()):
                if day.is_dir() and not any(day.iterdir()):
                    day.rmdir()
        self.module.counters["logs_erased"] += erased

    def on_request_end(self, link, msg) -> None:
        self._close(link.config.name)
        self._listings.pop(link.config.name, None)

    def _close(self, name: str) -> None:
        transfer = self._transfers.pop(name, None)
        if transfer is not None:
            transfer.file.close()

    # -- sending (once per bridge iteration) ---------------------------------------------------
    def send_due(self) -> None:
        news = getattr(self.logs, "news", None)
        while news:
            item = news.popleft()                 # e.g. "Logging stopped: No space left on device"
            self.module.statustext(item.text, int(item.severity))
        for name, listing in list(self._listings.items()):
            self._send_entries(name, listing)
        for name, transfer in list(self._transfers.items()):
            self._send_data(name, transfer)

    def _send_entries(self, name: str, listing: _Listing) -> None:
        link = self._links[name]
        entries = self.entries or []
        for _ in range(LOG_ENTRY_BATCH):
            if not link.answers.ready():
                return
            if entries:
                e = entries[listing.next_id]
                msg = ML.MAVLink_log_entry_message(listing.next_id, len(entries), listing.last_id, e.time_utc, e.size)
            else:
                msg = ML.MAVLink_log_entry_message(0, 0, 0, 0, 0)      # PX4's answer when there are no logs
            self.module.answer(link, msg)
            if listing.next_id >= listing.last_id:
                del self._listings[name]
                return
            listing.next_id += 1

    def _send_data(self, name: str, transfer: _Transfer) -> None:
        if transfer.sent_end:
            return
        link, bucket = self._links[name], self._buckets[name]
        for _ in range(LOG_DATA_PER_ITERATION):
            if not bucket.take():
                self.module.counters["log_data_paced"] += 1
                return
            want = min(LOG_DATA_SIZE, transfer.remaining)
            transfer.file.seek(transfer.offset)
            chunk = transfer.file.read(want)
            msg = ML.MAVLink_log_data_message(transfer.log_id, transfer.offset, len(chunk),
                                              chunk.ljust(LOG_DATA_SIZE, b"\0"))
            self.module.send(link, msg)
            self.module.counters["log_data_sent"] += 1
            transfer.offset += len(chunk)
            transfer.remaining -= len(chunk)
            if len(chunk) < LOG_DATA_SIZE or transfer.remaining == 0:
                transfer.sent_end = True          # the file stays open for re-requests of gaps
                return


__all__ = ["LOG_DATA_RATE", "LOG_DATA_SIZE", "LogFile", "LogProtocol", "LogSource", "list_logs"]

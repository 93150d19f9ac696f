"""Receiving: reading a link's socket within a budget, parsing each datagram afresh, counting what is
malformed by kind, and dispatching each message to its handler (a table keyed by message id).

A flood cannot starve the loop: each bridge iteration parses at most ``rx_budget`` datagrams per link
and reads the excess without parsing it (``rx_dropped_budget``).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.signing import AUTH_COUNTERS, Authentication, Signing

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices, Link

#: Datagrams parsed per link per bridge iteration. Parsing and dispatch cost 10-50 us of Python each,
#: holding the GIL the 500 Hz loop needs: 64 bound an iteration's work to a few ms however hard a
#: link is flooded, and far exceed what a ground station sends in 5 ms (the idle iteration period).
RX_BUDGET = 64
#: Datagrams read and dropped unparsed per link per iteration beyond the budget (a recv is ~1 us);
#: bounded too, so that a sender faster than our reads cannot keep the bridge in the drain.
RX_DRAIN_MAX = 1024
RX_MAX_DATAGRAM = 65535
#: pymavlink's names for a bad packet (MAVLink_bad_data.reason) -> counter; others: rx_undecodable.
BAD_DATA_COUNTERS = (("Bad prefix", "rx_garbage"), ("invalid MAVLink CRC", "rx_bad_crc"))
#: target_system of a message for every system.
BROADCAST_SYSTEM = 0

#: (link, message) -> None; a handler answers through the bridge.
MessageHandler = Callable[["Link", ML.MAVLink_message], None]


def parse_datagram(parser: ML.MAVLink, data: bytes) -> tuple[list, bool]:
    """The packets of one UDP datagram, and whether it ended inside a packet (truncated).

    A datagram carries whole packets, so each is parsed afresh: pymavlink's parser keeps a partial
    packet across calls, and a truncated datagram would otherwise take the start of the next (valid)
    one as the rest of its own and lose it. The reset sets what ``MAVLink.__init__`` sets.
    """
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = ML.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    msgs = parser.parse_buffer(data) or []
    return msgs, parser.buf_len() > 0


class Receiver:
    """Reads the bridge's links and hands each message to the handler of its id."""

    def __init__(self, module: BridgeServices, rx_budget: int = RX_BUDGET) -> None:
        self.module = module
        self.rx_budget = rx_budget
        self.handlers: dict[int, MessageHandler] = {ML.MAVLINK_MSG_ID_HEARTBEAT: self.on_heartbeat}
        self._drain_buffer = bytearray(RX_MAX_DATAGRAM)       # excess datagrams land here, unparsed

    def add(self, handlers: dict[int, MessageHandler]) -> None:
        """Add a protocol's handlers; a message id has one handler."""
        overlap = handlers.keys() & self.handlers.keys()
        assert not overlap, f"message ids handled twice: {sorted(overlap)}"
        self.handlers.update(handlers)

    def receive(self, link: Link) -> bool:
        """Parse up to ``rx_budget`` datagrams, then read and drop what else is queued. True when
        the budget was used up (the link is flooded)."""
        counters = self.module.counters
        for _ in range(self.rx_budget):
            try:
                data, addr = link.sock.recvfrom(RX_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                counters["rx_errors"] += 1
                return False
            counters["rx_datagrams"] += 1
            self._datagram(link, data, addr)
        self._drop_excess(link)
        return True

    def _drop_excess(self, link: Link) -> None:
        dropped = 0
        try:
            while dropped < RX_DRAIN_MAX:
                link.sock.recv_into(self._drain_buffer)
                dropped += 1
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.module.counters["rx_errors"] += 1
        self.module.counters["rx_dropped_budget"] += dropped

    def _malformed(self, counter: str) -> None:
        self.module.counters["rx_malformed"] += 1
        self.module.counters[counter] += 1

    def _datagram(self, link: Link, data: bytes, addr: tuple) -> None:
        self.module.log(data)
        try:
            msgs, truncated = parse_datagram(link.parser or link.mav, data)
        except Exception:  # noqa: BLE001: pymavlink raises on some malformed input
            return self._malformed("rx_undecodable")
        good = False
        signing = self.module.signing
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self._malformed(next((c for prefix, c in BAD_DATA_COUNTERS if msg.reason.startswith(prefix)),
                                     "rx_undecodable"))
            elif isinstance(msg, ML.MAVLink_unknown):
                # An id outside the dialect: its CRC cannot be checked, so it may well be garbage.
                self._malformed("rx_unknown_id")
            elif signing is None or self._authenticated(signing, msg):
                # With signing required, only a signed message may move the link's peer: an
                # unsigned heartbeat (allowed through) must not redirect the telemetry.
                good |= signing is None or not signing.signed_only or msg.get_signed()
                self._dispatch(link, msg)
        if truncated:
            self._malformed("rx_truncated")
        if good:
            # Answer whoever last wrote valid MAVLink to this link, as PX4 SITL does.
            link.remote = addr
            link.last_rx = time.monotonic()

    def _authenticated(self, signing: Signing, msg) -> bool:
        """Count the signature check's outcome; marks a validly signed message (get_signed())."""
        auth = signing.authenticate(msg)
        self.module.counters[AUTH_COUNTERS[auth]] += 1
        msg._signed = auth == Authentication.SIGNED     # pymavlink's flag: its parser has no key here
        if signing.admits(auth, msg.get_msgId()):
            return True
        self.module.counters["rx_rejected_unsigned"] += 1
        return False

    def _dispatch(self, link: Link, msg) -> None:
        counters = self.module.counters
        counters["rx_messages"] += 1
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (BROADCAST_SYSTEM, self.module.sysid):
            counters["rx_other_system"] += 1
            return
        handler = self.handlers.get(msg.get_msgId())
        if handler is None:
            counters["rx_unhandled"] += 1
            return
        link.peer = (msg.get_srcSystem(), msg.get_srcComponent())
        try:
            handler(link, msg)
        except Exception as exc:  # noqa: BLE001: the bridge must outlive any one bad message
            counters["rx_handler_errors"] += 1
            self.module.statustext(f"rejected {msg.get_type()}: {type(exc).__name__}", ML.MAV_SEVERITY_WARNING, link)

    def on_heartbeat(self, link, msg) -> None:
        """A ground station's heartbeat keeps the data link alive (COM_DL_LOSS_T); other senders'
        (onboard components, other vehicles) do not, as in PX4's telemetry status."""
        self.module.counters["heartbeats"] += 1
        if msg.type == ML.MAV_TYPE_GCS:
            self.module.counters["gcs_heartbeats"] += 1
            signing = self.module.signing
            # With signing required, an unsigned heartbeat (let through) does not keep the link alive.
            if signing is None or not signing.signed_only or msg.get_signed():
                self.module.commander.gcs_heartbeat()

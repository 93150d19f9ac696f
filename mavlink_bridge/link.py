"""What the MAVLink protocols share with the bridge that runs them: a link (its socket, parser, answer
budget and peer), its configuration, the token bucket that paces answers, and ``BridgeServices``, the
typed interface each protocol module is written against (PX4's mavlink module hands its protocols the
same: send, answer, broadcast, statustext, the commander, the telemetry, the counters). The protocol
modules import this module, never ``bridge``; ``bridge.MavlinkBridge`` imports them and implements it.
"""

from __future__ import annotations

import socket
import time
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol

from pymavlink.dialects.v20 import common as ML

if TYPE_CHECKING:
    import numpy as np

    from flightstack.navigation import Commander
    from flightstack.messages import TelemetrySnapshot

    from mavlink_bridge.signing import Signing


@dataclass
class LinkConfig:
    name: str
    local_port: int           # port we bind
    remote_port: int          # where we send until a peer writes to us
    remote_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"


class TokenBucket:
    """At most ``burst`` tokens at once, refilled at ``rate`` per second."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst = rate, burst
        self.tokens = float(burst)
        self._clock = clock
        self._last = clock()

    def ready(self) -> bool:
        """Is a token there (refilling first)?"""
        now = self._clock()
        self.tokens = min(self.burst, self.tokens + (now - self._last) * self.rate)
        self._last = now
        return self.tokens >= 1.0

    def take(self) -> bool:
        if not self.ready():
            return False
        self.tokens -= 1.0
        return True


@dataclass
class Link:
    config: LinkConfig
    sock: socket.socket
    mav: ML.MAVLink
    remote: tuple
    answers: TokenBucket
    last_rx: float = 0.0
    param_list: int | None = None          # index of the next PARAM_VALUE of a list in progress
    peer: tuple[int, int] = (0, 0)         # (system, component) of the message being handled: answers
                                           # are addressed to it (MAVProxy drops requests not for it)
    link_id: int = 0                       # MAVLink 2 signing's link id (the link's index)
    lost: bool = False                     # quiet for LINK_LOSS_S after having talked
    parser: ML.MAVLink | None = None       # when signing, a parser apart from the signing packer



class BridgeServices(Protocol):
    """The bridge as the protocol modules see it (``MavlinkBridge`` implements it)."""

    commander: Commander
    counters: Counter[str]
    sysid: int
    signing: Signing | None
    force_scale: np.ndarray | None
    telemetry: Callable[[], TelemetrySnapshot | None]

    def send(self, link: Link, msg) -> None: ...

    def answer(self, link: Link, msg) -> None: ...

    def broadcast(self, msg) -> None: ...

    def statustext(self, text: str, severity: int = ML.MAV_SEVERITY_INFO, link: Link | None = None) -> None: ...

    def log(self, buf: bytes) -> None: ...

"""TIMESYNC: answer a ground station's request (tc1 == 0) with our clock, so that it can estimate the
link's latency and our clock's offset. We do not sync to theirs (the simulation keeps its own time)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as ML

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices
    from mavlink_bridge.receiver import MessageHandler


class Timesync:
    def __init__(self, module: BridgeServices) -> None:
        self.module = module

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {ML.MAVLINK_MSG_ID_TIMESYNC: self.on_timesync}

    def on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:                     # a request; tc1 != 0 is an answer to someone's request
            self.module.answer(link, ML.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

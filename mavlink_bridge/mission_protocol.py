"""The MAVLink mission protocol: upload (MISSION_COUNT, then MISSION_REQUEST_INT per item, retried),
download (MISSION_REQUEST_LIST), clear, set current, and the mission's progress as news.

Only the mission plan (MAV_MISSION_TYPE_MISSION) is kept; fences and rally points are acknowledged
empty, as PX4 does without them. ``mission.py`` converts the items; this module runs the exchanges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.mission import MissionError, to_mission
from mavlink_bridge.streams import mission_current

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices, Link
    from mavlink_bridge.receiver import MessageHandler

#: Items a mission may have (a larger MISSION_COUNT is answered MAV_MISSION_NO_SPACE).
MAX_MISSION_ITEMS = 500
#: An upload asks again for the item it waits for after this long [s], at most UPLOAD_RETRIES times.
UPLOAD_RETRY_S = 1.0
UPLOAD_RETRIES = 5
#: MISSION_ITEM's float frames -> the MISSION_ITEM_INT frames a download sends them as.
INT_FRAMES = {ML.MAV_FRAME_GLOBAL: ML.MAV_FRAME_GLOBAL_INT,
              ML.MAV_FRAME_GLOBAL_RELATIVE_ALT: ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def _mission_type(msg) -> int:
    # MAVLink 1 messages have no mission_type: they are about the mission plan.
    return getattr(msg, "mission_type", ML.MAV_MISSION_TYPE_MISSION)


@dataclass
class _Upload:
    link: Link
    count: int
    items: list = field(default_factory=list)
    next_seq: int = 0
    last_request: float = 0.0
    retries: int = 0


class MissionProtocol:
    """A bridge's mission: the items as uploaded (for download) and the upload in progress."""

    def __init__(self, module: BridgeServices) -> None:
        self.module = module
        self.items: list = []                    # as received, for download
        self.upload: _Upload | None = None
        self._last_progress: tuple[int, int, int] | None = None    # (seq, total, state) last broadcast

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_MISSION_COUNT: self.on_mission_count,
            ML.MAVLINK_MSG_ID_MISSION_ITEM_INT: self.on_mission_item,
            ML.MAVLINK_MSG_ID_MISSION_ITEM: self.on_mission_item,
            ML.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self.on_mission_request_list,
            ML.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self.on_mission_request,
            ML.MAVLINK_MSG_ID_MISSION_REQUEST: self.on_mission_request,
            ML.MAVLINK_MSG_ID_MISSION_ACK: self.on_mission_ack,
            ML.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self.on_mission_clear_all,
            ML.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self.on_mission_set_current,
        }

    def _ack(self, link, result: int, mission_type: int = ML.MAV_MISSION_TYPE_MISSION) -> None:
        self.module.answer(link, ML.MAVLink_mission_ack_message(*link.peer, result, mission_type))

    # -- upload --------------------------------------------------------------------------------
    def on_mission_count(self, link, msg) -> None:
        mission_type = _mission_type(msg)
        if mission_type != ML.MAV_MISSION_TYPE_MISSION:
            return self._ack(link, ML.MAV_MISSION_ACCEPTED if msg.count == 0 else ML.MAV_MISSION_UNSUPPORTED,
                             mission_type)
        if msg.count == 0:
            return self._store(link, [])
        if msg.count > MAX_MISSION_ITEMS:
            self.module.counters["mission_count_too_large"] += 1
            return self._ack(link, ML.MAV_MISSION_NO_SPACE)
        if self.upload is not None and self.upload.link is not link:
            # Another ground station's upload is in progress: it is not taken over (PX4 answers so).
            self.module.counters["mission_upload_busy"] += 1
            return self._ack(link, ML.MAV_MISSION_DENIED)
        self.upload = _Upload(link, msg.count)
        self._request_item(self.upload)

    def _request_item(self, up: _Upload) -> None:
        up.last_request = time.monotonic()
        self.module.answer(up.link, ML.MAVLink_mission_request_int_message(
            *up.link.peer, up.next_seq, ML.MAV_MISSION_TYPE_MISSION))

    def upload_timeouts(self, now: float) -> None:
        """Ask again for the item an upload waits for; give the upload up after UPLOAD_RETRIES."""
        up = self.upload
        if up is None or now - up.last_request < UPLOAD_RETRY_S:
            return
        up.retries += 1
        if up.retries > UPLOAD_RETRIES:
            self.upload = None
            self.module.counters["mission_upload_timeouts"] += 1
            self._ack(up.link, ML.MAV_MISSION_OPERATION_CANCELLED)
            self.module.statustext("mission upload timed out", ML.MAV_SEVERITY_WARNING, up.link)
            return
        self._request_item(up)

    def on_mission_item(self, link, msg) -> None:
        """MISSION_ITEM_INT, or MISSION_ITEM (float lat/lon) from older ground stations."""
        up = self.upload
        if up is None or link is not up.link:
            self.module.counters["mission_item_unexpected"] += 1
            return self._ack(link, ML.MAV_MISSION_DENIED)
        if msg.seq != up.next_seq:
            self.module.counters["mission_item_out_of_sequence"] += 1
            return self._request_item(up)
        up.items.append(msg)
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            return self._request_item(up)
        self.upload = None
        self._store(link, up.items)

    def _store(self, link, items: list) -> None:
        # The ACK first, then why (the order of COMMAND_ACK and its reason).
        try:
            mission = to_mission(items)
        except MissionError as exc:
            self.module.counters["missions_rejected"] += 1
            self._ack(link, ML.MAV_MISSION_UNSUPPORTED)
            return self.module.statustext(f"mission rejected: {exc}", ML.MAV_SEVERITY_WARNING, link)
        outcome = self.module.commander.set_mission(mission)
        if not outcome.accepted:
            self.module.counters["missions_rejected"] += 1
            self._ack(link, ML.MAV_MISSION_DENIED)
            return self.module.statustext(outcome.reason, ML.MAV_SEVERITY_WARNING, link)
        self.items = list(items)
        self._ack(link, ML.MAV_MISSION_ACCEPTED)

    # -- download, clear, current --------------------------------------------------------------
    def on_mission_request_list(self, link, msg) -> None:
        if _mission_type(msg) != ML.MAV_MISSION_TYPE_MISSION:
            return self.module.answer(link, ML.MAVLink_mission_count_message(*link.peer, 0, msg.mission_type))
        self.module.answer(link, ML.MAVLink_mission_count_message(*link.peer, len(self.items), ML.MAV_MISSION_TYPE_MISSION))

    def on_mission_request(self, link, msg) -> None:
        """MISSION_REQUEST_INT or MISSION_REQUEST: answered with MISSION_ITEM_INT either way."""
        if not 0 <= msg.seq < len(self.items):
            return self._ack(link, ML.MAV_MISSION_INVALID_SEQUENCE)
        it = self.items[msg.seq]
        if it.get_type() == "MISSION_ITEM":
            x, y = int(round(it.x * 1e7)), int(round(it.y * 1e7))
            frame = INT_FRAMES.get(it.frame, it.frame)
        else:
            x, y, frame = it.x, it.y, it.frame
        self.module.answer(link, ML.MAVLink_mission_item_int_message(
            *link.peer, msg.seq, frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3,
            it.param4, x, y, it.z, 0))

    def on_mission_ack(self, link, msg) -> None:
        self.module.counters["mission_acks_received"] += 1

    def on_mission_clear_all(self, link, msg) -> None:
        if _mission_type(msg) != ML.MAV_MISSION_TYPE_MISSION:
            return self._ack(link, ML.MAV_MISSION_ACCEPTED, msg.mission_type)
        self._store(link, [])

    def on_mission_set_current(self, link, msg) -> None:
        outcome = self.module.commander.set_mission_current(msg.seq)
        if not outcome.accepted:
            return self.module.statustext(outcome.reason, ML.MAV_SEVERITY_WARNING, link)
        self.module.answer(link, mission_current(self.module.telemetry()))

    def forward_progress(self, events: list) -> None:
        """Broadcast the commander's mission events (every item reached, the last one too) and a
        change of current item or mission state (MISSION_CURRENT), as PX4 does."""
        for kind, seq in events:
            if kind == "reached":
                self.module.broadcast(ML.MAVLink_mission_item_reached_message(seq))
        snap = self.module.telemetry()
        if snap is None:
            return
        progress = (snap.mission_current, snap.mission_count, snap.mission_state)
        if progress != self._last_progress:
            self._last_progress = progress
            self.module.broadcast(mission_current(snap))

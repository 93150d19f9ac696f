"""The MAVLink parameter protocol: PARAM_REQUEST_LIST (sent paced), PARAM_REQUEST_READ, PARAM_SET.

A list is not sent at once: each link has at most one in progress, which sends PARAM_LIST_BATCH
values per bridge iteration while the link's answer budget has tokens, so that a list waits for
tokens rather than losing values, and a flood of requests costs one list.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.params import ParamError, ParamTable, decode_value, encode_value

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices, Link
    from mavlink_bridge.receiver import MessageHandler

#: PARAM_VALUEs of a list in progress sent per link per iteration: a list is paced over a few
#: iterations rather than sent at once, and waits for answer tokens rather than losing values.
PARAM_LIST_BATCH = 4


def param_name(msg) -> str:
    """A param_id: 16 chars, NUL-padded, bytes or str depending on pymavlink's version."""
    raw = msg.param_id
    return (raw if isinstance(raw, str) else raw.decode(errors="replace")).rstrip("\x00")


class ParamProtocol:
    """A bridge's parameter requests (the table is the flight stack's)."""

    def __init__(self, module: BridgeServices, params: ParamTable) -> None:
        self.module = module
        self.params = params

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.on_param_request_list,
            ML.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.on_param_request_read,
            ML.MAVLINK_MSG_ID_PARAM_SET: self.on_param_set,
        }

    def _value(self, link, name: str) -> None:
        p = self.params.get(name)
        self.module.answer(link, ML.MAVLink_param_value_message(
            name.encode(), encode_value(p.type, p.value), p.type, len(self.params), self.params.index(name)))

    def on_param_request_list(self, link, msg) -> None:
        if link.param_list is not None:
            # Coalesced: the list in progress will deliver every value; a flood of requests costs
            # one list, not one per request.
            self.module.counters["param_lists_coalesced"] += 1
            return
        link.param_list = 0

    def continue_lists(self, links: list[Link]) -> None:
        """Send the next batch of each link's list in progress (once per bridge iteration)."""
        if all(link.param_list is None for link in links):
            return
        names = self.params.names()
        for link in links:
            for _ in range(PARAM_LIST_BATCH):
                if link.param_list is None or not link.answers.ready():
                    break
                if link.param_list < len(names):
                    self._value(link, names[link.param_list])
                link.param_list += 1
                if link.param_list >= len(names):
                    link.param_list = None

    def on_param_request_read(self, link, msg) -> None:
        name = param_name(msg)
        try:
            if msg.param_index >= 0:                # an index, if given, wins over the name
                name = self.params.by_index(msg.param_index).name
            self._value(link, name)
        except ParamError as exc:
            self.module.statustext(str(exc), ML.MAV_SEVERITY_WARNING, link)

    def on_param_set(self, link, msg) -> None:
        name = param_name(msg)
        try:
            p = self.params.get(name)
            if msg.param_type != p.type:
                # A value of another type is another bit pattern: decoding it as ours would set garbage.
                raise ParamError(f"{name}: type {msg.param_type}, expected {p.type}")
            self.params.set(name, decode_value(p.type, msg.param_value))
        except ParamError as exc:
            self.module.counters["param_set_rejected"] += 1
            self.module.statustext(str(exc), ML.MAV_SEVERITY_WARNING, link)
            if name in self.params.names():
                self._value(link, name)           # the unchanged value, as PX4 answers
            return
        self._value(link, name)

"""Hostile input at the bridge's receive step (a real UDP socket, an unstarted bridge): every malformed
kind moves exactly its own counter, and rejected setpoints leave the offboard state untouched."""

import math

import numpy as np
import pytest

from mavlink_helpers import wait  # noqa: F401 (sets MAVLINK20 first)
from pymavlink.dialects.v20 import common as ML

from test_bridge_flood import Peer

NAN = math.nan
POS_ONLY = 0b110111111000


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


def unknown_id_frame(mav) -> bytes:
    """A MAVLink 2 frame with a message id outside the dialect (its CRC cannot be checked)."""
    good = bytearray(ML.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(mav))
    good[7:10] = (0xABCDE).to_bytes(3, "little")
    return bytes(good)


def malformed_counters(counters) -> dict:
    return {k: v for k, v in counters.items() if k.startswith("rx_") and k not in ("rx_datagrams", "rx_malformed")}


@pytest.mark.parametrize("kind, counter", [
    ("unknown id", "rx_unknown_id"),
    ("bad crc, then a good packet in the same datagram", "rx_bad_crc"),
    ("two truncated", "rx_truncated"),
])
def test_more_malformed_kinds_each_move_their_counter(peer, kind, counter):
    good = peer.heartbeat()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    datagrams = {"unknown id": [unknown_id_frame(peer.mav)],
                 "bad crc, then a good packet in the same datagram": [bytes(bad_crc) + peer.heartbeat()],
                 "two truncated": [good[:5], good[:-1]]}[kind]
    for d in datagrams:
        peer.send(d)
    peer.bridge._receive(peer.link)
    got = malformed_counters(peer.bridge.counters)
    expected = {counter: len(datagrams)}
    if kind.startswith("bad crc"):
        expected["rx_messages"] = 1                    # the good packet after the bad one is parsed
    assert got == expected, got
    assert peer.bridge.counters["rx_malformed"] == len(datagrams)
    assert peer.bridge.counters["gcs_heartbeats"] == (1 if kind.startswith("bad crc") else 0)


BAD_SETPOINTS = {
    "NaN position": lambda m: ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, NAN, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0),
    "inf position": lambda m: ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, math.inf, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0),
    "outside the envelope": lambda m: ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, 5000.0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0),
    "unsupported frame": lambda m: ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_BODY_OFFSET_NED, POS_ONLY, 1.0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0),
    "NaN yaw": lambda m: ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b100111111000, 1.0, 0, -2, 0, 0, 0, 0, 0, 0, NAN, 0),
    "zero quaternion": lambda m: ML.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, [0.0] * 4, 0, 0, 0, 0.5),
    "NaN quaternion": lambda m: ML.MAVLink_set_attitude_target_message(0, 1, 1, 0b111, [NAN, 0, 0, 0], 0, 0, 0, 0.5),
}


def test_rejected_setpoints_leave_the_offboard_reference_unchanged(peer):
    nav = peer.bridge.commander.navigator
    peer.send(ML.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(peer.mav))
    peer.bridge._receive(peer.link)
    accepted = nav._offboard                       # the navigator's setpoint (frozen dataclasses)
    accepted_arrays = [a.copy() for a in accepted.arrays()]
    assert np.allclose(accepted.linear.position - peer.bridge.commander.home, [2.0, 1.0, 3.0])   # NED -> ENU
    stamps = list(nav._offboard_stamps)
    for make in BAD_SETPOINTS.values():
        peer.send(make(peer.mav).pack(peer.mav))
    peer.bridge._receive(peer.link)
    assert peer.bridge.counters["setpoints_rejected"] == len(BAD_SETPOINTS)
    assert nav._offboard is accepted                 # not replaced, not merged into
    assert all(np.array_equal(a, b) for a, b in zip(nav._offboard.arrays(), accepted_arrays))
    assert nav._offboard_stamps == stamps            # a rejected setpoint does not keep a stream alive
    texts = [m.text for m in peer.received() if m.get_type() == "STATUSTEXT"]
    assert len(texts) == len(BAD_SETPOINTS) and all("rejected" in t for t in texts)

"""The MAVLink bridge under a flood: receive budget, a fresh parse per datagram, bounded answers, and
every protocol answering a normal ground station afterwards. Real UDP on loopback, pymavlink packing."""

import socket
import sys
import time

import pytest

from repo import TOOLS
from mavlink_helpers import free_udp_ports, start_sitl, wait  # sets MAVLINK20 first
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import Commander, CommanderParams
from mavlink_bridge import bridge as B
from mavlink_bridge.params import MAV_PARAM_TYPE_REAL32, Param, ParamTable

sys.path.insert(0, str(TOOLS))
import fuzz_mavlink  # noqa: E402

BUDGET = 8                        # small, so that 5 budgets fit the 64 KiB receive buffer with room
PARAM_COUNT = 10
FLOOD_DATAGRAMS = 10_000
FLOOD_RATE = 10_000.0             # per second: slow enough that the bridge sees most of them


class Peer:
    """A ground station's socket facing an unstarted bridge's single link (so that the test calls
    the bridge's receive step itself, with the socket filled first)."""

    def __init__(self, rx_budget: int = BUDGET, **bridge_args) -> None:
        local, remote = free_udp_ports(2)
        params = ParamTable()
        for i in range(PARAM_COUNT):
            params.add(Param(f"TEST_P{i}", MAV_PARAM_TYPE_REAL32, float(i), 0.0, 100.0, "", "test"))
        self.bridge = B.MavlinkBridge(Commander(0.002, CommanderParams()), params, lambda: None,
                                      [B.LinkConfig("gcs", local, remote)], rx_budget=rx_budget, **bridge_args)
        self.link = self.bridge.links[0]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", remote))
        self.sock.settimeout(0.5)
        self.target = ("127.0.0.1", local)
        self.mav = ML.MAVLink(None, srcSystem=255, srcComponent=ML.MAV_COMP_ID_MISSIONPLANNER)

    def heartbeat(self) -> bytes:
        return ML.MAVLink_heartbeat_message(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(self.mav)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)       # loopback: queued at the bridge when sendto returns

    def received(self) -> list:
        parser = ML.MAVLink(None)
        msgs = []
        self.sock.setblocking(False)
        try:
            while True:
                msgs += parser.parse_buffer(self.sock.recv(65535)) or []
        except BlockingIOError:
            return msgs

    def close(self) -> None:
        self.bridge.stop()
        self.sock.close()


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


def test_receive_budget_parses_the_budget_and_drops_the_rest_unparsed(peer):
    for _ in range(5 * BUDGET):
        peer.send(peer.heartbeat())
    c = peer.bridge.counters
    peer.bridge._receive(peer.link)
    assert c["rx_datagrams"] == BUDGET and c["gcs_heartbeats"] == BUDGET
    assert c["rx_dropped_budget"] == 4 * BUDGET
    peer.bridge._receive(peer.link)                  # nothing left queued: the excess was drained
    assert c["rx_datagrams"] == BUDGET and c["rx_dropped_budget"] == 4 * BUDGET


def test_a_valid_packet_after_a_truncated_datagram_is_accepted(peer):
    c = peer.bridge.counters
    good = peer.heartbeat()
    peer.send(good[: len(good) // 2])
    peer.bridge._receive(peer.link)
    assert c["rx_truncated"] == 1 and c["gcs_heartbeats"] == 0
    peer.send(peer.heartbeat())
    peer.bridge._receive(peer.link)
    assert c["gcs_heartbeats"] == 1 and c["rx_malformed"] == 1


@pytest.mark.parametrize("kind, counter", [("garbage", "rx_garbage"), ("truncated", "rx_truncated"),
                                           ("bad_crc", "rx_bad_crc")])
def test_each_malformed_kind_has_its_counter(peer, kind, counter):
    good = peer.heartbeat()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    datagram = {"garbage": b"no start marker in here", "truncated": good[:-3], "bad_crc": bytes(bad_crc)}[kind]
    peer.send(datagram)
    peer.bridge._receive(peer.link)
    malformed = {k: v for k, v in peer.bridge.counters.items() if k.startswith("rx_") and k not in
                 ("rx_datagrams", "rx_malformed")}
    assert malformed == {counter: 1}
    assert peer.bridge.counters["rx_malformed"] == 1


def test_answers_are_bounded_by_the_token_bucket():
    burst = 5
    peer = Peer(rx_budget=B.RX_BUDGET, answer_burst=burst, answer_rate=1e-6)     # no refill meanwhile
    try:
        for _ in range(3 * burst):
            peer.send(ML.MAVLink_timesync_message(0, 1).pack(peer.mav))
        peer.bridge._receive(peer.link)
        answers = [m for m in peer.received() if m.get_type() == "TIMESYNC"]
        assert len(answers) == burst
        assert peer.bridge.counters["tx_answers_suppressed"] == 2 * burst
    finally:
        peer.close()


def test_param_lists_are_coalesced_and_paced(peer):
    for _ in range(3):
        peer.send(ML.MAVLink_param_request_list_message(1, 1).pack(peer.mav))
    peer.bridge._receive(peer.link)
    assert peer.bridge.counters["param_lists_coalesced"] == 2
    peer.bridge._continue_param_lists()
    assert len(peer.received()) == B.PARAM_LIST_BATCH            # paced: one batch per iteration
    for _ in range(PARAM_COUNT):
        peer.bridge._continue_param_lists()
    values = peer.received()
    assert len(values) == PARAM_COUNT - B.PARAM_LIST_BATCH       # one list, not three
    assert peer.link.param_list is None


def test_every_protocol_answers_after_a_fuzz_burst_and_answers_stay_bounded(tmp_path):
    server, gcs = start_sitl(tmp_path, speed=1.0)
    try:
        gcs.close()                      # the fuzz tool's ground station takes the port
        station = fuzz_mavlink.GroundStation(server.config.gcs_port)
        wait(station.conn, "HEARTBEAT")  # and learns where the vehicle is
        datagrams = [d for _, d in fuzz_mavlink.generate(FLOOD_DATAGRAMS, seed=1)]
        links = server.bridge.links
        c = server.bridge.counters
        tx0, rx0 = c["tx_packets"], c["rx_datagrams"] + c["rx_dropped_budget"]
        t0 = time.monotonic()
        sent = fuzz_mavlink.blast(datagrams, [("127.0.0.1", link.config.local_port) for link in links], FLOOD_RATE)
        settle_until = time.monotonic() + 0.2       # let the bridge work off what the kernel queued
        while time.monotonic() < settle_until:
            time.sleep(0.01)
        window = time.monotonic() - t0
        tx = c["tx_packets"] - tx0
        received = c["rx_datagrams"] + c["rx_dropped_budget"] - rx0
        assert sent["sent"] == FLOOD_DATAGRAMS and received > FLOOD_DATAGRAMS // 4
        # The bound: each link's bucket (full burst, then its rate) plus the telemetry streams of
        # every link, plus a few STATUSTEXTs the commander may broadcast. Unbounded, the 2,500
        # requests of the burst (a ninth of them whole parameter lists) would get ~8,000 packets back.
        telemetry = sum(server.bridge.rates.values()) * window + len(B.DEFAULT_RATES)
        allowance = len(links) * (B.ANSWER_BURST + B.ANSWER_RATE * window)
        bound = allowance + len(links) * telemetry + 10
        assert tx < bound, (tx, bound)
        # The buckets engaged whenever the answers asked for went past them: nothing suppressed is right
        # only if what was sent stayed within their allowance (a busy machine parses fewer requests in
        # the window, so fewer answers are asked for: seen in full-suite runs on the 2-core VM).
        assert c["tx_answers_suppressed"] > 0 or tx - len(links) * telemetry <= allowance + 10, \
            (c["tx_answers_suppressed"], tx, allowance)
        answers = station.probe()
        assert all(v is not None for v in answers.values()), answers
        station.close()
    finally:
        server.stop()

"""The tlog read by pymavlink's own reader: complete (one record per packet the bridge counted),
timestamps never decreasing, no bad data; and after SIGKILL in flight, readable up to its last
complete record."""

import os
import signal
import struct
import subprocess
import sys
import time

from mavlink_helpers import command, free_udp_ports, start_sitl, wait  # sets MAVLINK20 first
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.tlog import TlogWriter

RECORD_HEADER = 8          # big-endian microseconds, then the packet


def read_tlog(path):
    """(messages, timestamps [s]) as pymavlink reads the file; every record's bytes accounted for."""
    log = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    msgs, stamps = [], []
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        msgs.append(msg)
        stamps.append(msg._timestamp)
    return msgs, stamps


def records(path) -> list[tuple[int, bytes]]:
    """The records by the format itself (timestamp, then one MAVLink packet whose length its header
    gives), independent of pymavlink; a partial last record is left out."""
    data = path.read_bytes()
    out, i = [], 0
    while i + RECORD_HEADER + 3 <= len(data):
        usec = struct.unpack(">Q", data[i:i + RECORD_HEADER])[0]
        start = i + RECORD_HEADER
        magic, length = data[start], data[start + 1]
        if magic == 0xFD:
            size = 10 + length + 2 + (13 if data[start + 2] & 1 else 0)
        elif magic == 0xFE:
            size = 6 + length + 2
        else:
            size = None                                  # a received datagram that is not MAVLink
        if size is None or start + size > len(data):
            break
        out.append((usec, data[start:start + size]))
        i = start + size
    return out


def test_tlog_counts_match_the_bridge_timestamps_never_decrease(tmp_path):
    server, gcs = start_sitl(tmp_path, speed=4.0)
    try:
        wait(gcs, "HEARTBEAT")
        gcs.target_system, gcs.target_component = 1, 1
        command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        gcs.mav.param_request_list_send(1, 1)
        time.sleep(1.0)
    finally:
        server.stop()
        gcs.close()
    c = server.bridge.counters
    msgs, stamps = read_tlog(tmp_path / "sitl.tlog")
    assert server.bridge.tlog.packets == c["tx_packets"] + c["rx_datagrams"]
    assert len(msgs) == server.bridge.tlog.packets            # every valid packet, nothing else
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])), "timestamps decrease"
    assert len(records(tmp_path / "sitl.tlog")) == len(msgs)


def test_timestamps_never_decrease_when_the_clock_steps_back(tmp_path, monkeypatch):
    writer = TlogWriter(tmp_path / "x.tlog")
    packet = ML.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(ML.MAVLink(None, 1, 1))
    for stamp in (100.0, 101.0, 50.0, 102.0):               # the wall clock stepped back once
        writer.write(packet, stamp)
    writer.close()
    assert [u for u, _ in records(tmp_path / "x.tlog")] == [100_000_000, 101_000_000, 101_000_000, 102_000_000]


def test_tlog_after_sigkill_in_flight_is_readable_to_its_last_complete_record(tmp_path):
    gcs_port, gcs_local, api_port, api_local = free_udp_ports(4)
    tlog = tmp_path / "killed.tlog"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "serve", "--quiet", "--speed", "4", "--gcs-port", str(gcs_port),
         "--gcs-local-port", str(gcs_local), "--api-port", str(api_port), "--api-local-port", str(api_local),
         "--tlog", str(tlog)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    try:
        # armable once booted (sitl/boot.py: MAV_STATE_BOOT until the flight kernels are loaded)
        wait(gcs, "HEARTBEAT", lambda m: m.system_status == ML.MAV_STATE_STANDBY, timeout=120.0)
        command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
        wait(gcs, "LOCAL_POSITION_NED", lambda m: m.z < -0.5, timeout=30.0)      # in flight
        time.sleep(1.5)                                      # past a flush, mid-way to the next
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        gcs.close()
    assert proc.returncode == -signal.SIGKILL
    complete = records(tlog)
    msgs, stamps = read_tlog(tlog)
    size = tlog.stat().st_size
    consumed = sum(RECORD_HEADER + len(p) for _, p in complete)
    assert len(complete) > 100 and size - consumed < RECORD_HEADER + 280        # at most one partial record
    assert len(msgs) == len(complete)                       # pymavlink reads every complete record
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    assert any(m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.5 for m in msgs)   # the flight is in it

"""Small pymavlink ground-station helpers, shared by the example tools and the tests."""

from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")       # pymavlink speaks MAVLink 2, as PX4 and QGC do


def wait(conn, msg_type, condition=lambda m: True, timeout: float = 10.0):
    """The next message of a type (or list of types) meeting the condition; AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=msg_type, blocking=True, timeout=0.2)
        if msg is not None and condition(msg):
            return msg
    raise AssertionError(f"no {msg_type} meeting the condition within {timeout:g} s")


def command(conn, cmd: int, *params, target: tuple[int, int] = (1, 1), timeout: float = 5.0):
    """Send COMMAND_LONG and return its COMMAND_ACK."""
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(target[0], target[1], cmd, 0, *p)
    return wait(conn, "COMMAND_ACK", lambda m: m.command == cmd, timeout)


def free_udp_ports(count: int) -> list[int]:
    """Loopback UDP ports free right now (for tests and benchmarks that run several vehicles)."""
    socks, ports = [], []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports

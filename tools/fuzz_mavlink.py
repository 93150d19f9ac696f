#!/usr/bin/env python3
"""Flood and fuzz a served vehicle's MAVLink ports, then check that every protocol still answers.

    python tools/fuzz_mavlink.py [--count 100000] [--rate 0] [--allocator mbno] [--serve inprocess]
                                 [--mix garbage=15,truncated=15,bad_crc=15,random=30,request=25]
                                 [--unsafe] [--seed 0] [--json FILE] [--code-root DIR] [--sink | --decoy-bridge]

Sends ``--count`` datagrams at ``--rate`` per second (0: as fast as one process can) to both
ports the vehicle *receives* on (``ServeConfig.gcs_local_port`` and ``api_local_port``), from a
separate process so that the sender does not share the served loop's GIL. The kinds:

- ``garbage``: random bytes, sometimes seeded with MAVLink start markers;
- ``truncated``: a valid MAVLink 2 frame cut short;
- ``bad_crc``: a valid frame with its checksum broken;
- ``random``: a valid-CRC MAVLink 2 message of any type of pymavlink's common dialect, fields
  random or extreme (NaN, +-inf, the integer limits, wrong or broadcast targets);
- ``request``: a well-formed request the vehicle answers (PARAM_REQUEST_LIST and _READ,
  MISSION_REQUEST_LIST and _INT, REQUEST_MESSAGE, AUTOPILOT_CAPABILITIES, TIMESYNC, ...).

Without ``--unsafe``, messages and commands that change the flight (arming, modes, take-off and
landing, missions, parameters, setpoints, stream rates) go to another system id, so the vehicle
keeps flying and the measurement stays one of the bridge, not of a landing.

``--serve inprocess`` (default) runs ``SitlServer`` in this process, which gives the loop's perf
counters (tick overruns, tick time p99 before and during the flood); ``subprocess`` runs
``python -m sitl serve`` and reads its overruns from its exit line; ``none`` attacks a vehicle
already serving on the default ports. The vehicle is armed and taken off to 2 m over MAVLink
first. After the flood a normal pymavlink ground station, on each link, times heartbeat,
PARAM_REQUEST_READ, MISSION_REQUEST_LIST and COMMAND_LONG (REQUEST_MESSAGE AUTOPILOT_VERSION).
Prints a JSON summary; exits 1 when an answer took longer than 1 s (a heartbeat: its period plus
scheduling slack), the motors left their bounds or the loop stopped, 2 on bad arguments.
``--code-root`` imports the flight stack from another checkout (to measure an older bridge).
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import multiprocessing
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parents[1]

from pymavlink.dialects.v20 import common as ML  # noqa: E402

KINDS = ("garbage", "truncated", "bad_crc", "random", "request")
DEFAULT_MIX = {"garbage": 15, "truncated": 15, "bad_crc": 15, "random": 30, "request": 25}
VEHICLE_SYSID = 1
FUZZ_SYSID = 77                       # the attacker's own system id
ANSWER_DEADLINE_S = 1.0               # every request must be answered within this after the flood
HEARTBEAT_SLACK_S = 0.25              # a heartbeat is due once a period; this covers scheduling
MAX_DATAGRAM = 280                    # the longest MAVLink 2 frame (signed, 255-byte payload)
TAKEOFF_ALTITUDE_M = 2.5  # MIS_TAKEOFF_ALT: PX4 raises lower take-offs to it

#: Message types that change the vehicle's state; without --unsafe they target another system.
STATEFUL_MESSAGES = frozenset({
    "SET_MODE", "PARAM_SET", "PARAM_EXT_SET", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT",
    "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET", "REQUEST_DATA_STREAM", "COMMAND_LONG",
    "COMMAND_INT", "MANUAL_CONTROL", "SET_ACTUATOR_CONTROL_TARGET",
})
#: Commands that only ask for an answer: the safe fuzzer sends them (and unknown ones) to the vehicle.
REQUEST_COMMANDS = (ML.MAV_CMD_REQUEST_MESSAGE, ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                    ML.MAV_CMD_REQUEST_PROTOCOL_VERSION, ML.MAV_CMD_GET_HOME_POSITION)
#: Commands the bridge acts on that change the flight (never sent to the vehicle without --unsafe).
STATEFUL_COMMANDS = frozenset({
    ML.MAV_CMD_COMPONENT_ARM_DISARM, ML.MAV_CMD_NAV_TAKEOFF, ML.MAV_CMD_NAV_LAND,
    ML.MAV_CMD_NAV_RETURN_TO_LAUNCH, ML.MAV_CMD_MISSION_START, ML.MAV_CMD_DO_SET_MODE,
    ML.MAV_CMD_DO_REPOSITION, ML.MAV_CMD_SET_MESSAGE_INTERVAL,
})

INT_RANGES = {
    "int8_t": (-(1 << 7), (1 << 7) - 1), "uint8_t": (0, (1 << 8) - 1),
    "int16_t": (-(1 << 15), (1 << 15) - 1), "uint16_t": (0, (1 << 16) - 1),
    "int32_t": (-(1 << 31), (1 << 31) - 1), "uint32_t": (0, (1 << 32) - 1),
    "int64_t": (-(1 << 63), (1 << 63) - 1), "uint64_t": (0, (1 << 64) - 1),
}
FLOAT32_MAX = 3.4028234e38
EXTREME_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, FLOAT32_MAX, -FLOAT32_MAX, 1e-45, 1.0, -1.0)


# -- the generator (a library function: the tests use it) -------------------------------------
class _Generator:
    def __init__(self, rng: random.Random, unsafe: bool) -> None:
        self.rng = rng
        self.unsafe = unsafe
        self.mav = ML.MAVLink(None, srcSystem=FUZZ_SYSID, srcComponent=ML.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.classes = sorted(ML.mavlink_map.values(), key=lambda c: c.id)
        self.kind_makers = {"garbage": self.garbage, "truncated": self.truncated, "bad_crc": self.bad_crc,
                            "random": lambda: self.random_message().pack(self.mav),
                            "request": lambda: self.request().pack(self.mav)}
        self.requests = (
            lambda: ML.MAVLink_param_request_list_message(*self.targets()),
            lambda: ML.MAVLink_param_request_read_message(*self.targets(), b"CTL_POS_P", -1),
            lambda: ML.MAVLink_param_request_read_message(*self.targets(), b"", self.rng.randint(-1, 40)),
            lambda: ML.MAVLink_mission_request_list_message(*self.targets(), ML.MAV_MISSION_TYPE_MISSION),
            lambda: ML.MAVLink_mission_request_int_message(*self.targets(), self.rng.randint(0, 3),
                                                           ML.MAV_MISSION_TYPE_MISSION),
            lambda: ML.MAVLink_command_long_message(*self.targets(), ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                                    ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
            lambda: ML.MAVLink_command_long_message(*self.targets(), ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                                    ML.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0),
            lambda: ML.MAVLink_command_long_message(*self.targets(), self.rng.choice(REQUEST_COMMANDS), 0,
                                                    1, 0, 0, 0, 0, 0, 0),
            lambda: ML.MAVLink_timesync_message(0, self.rng.randint(1, 1 << 62)),
        )

    def targets(self) -> tuple[int, int]:
        return VEHICLE_SYSID, self.rng.choice((0, 1))

    # kinds
    def frame(self) -> bytes:
        return self.random_message().pack(self.mav) if self.rng.random() < 0.5 else self.request().pack(self.mav)

    def garbage(self) -> bytes:
        data = bytearray(self.rng.randbytes(self.rng.randint(1, MAX_DATAGRAM)))
        for _ in range(self.rng.randint(0, 3)):           # start markers make the parser try harder
            data[self.rng.randrange(len(data))] = self.rng.choice((ML.PROTOCOL_MARKER_V1, ML.PROTOCOL_MARKER_V2))
        return bytes(data)

    def truncated(self) -> bytes:
        whole = self.frame()
        return whole[: self.rng.randint(1, len(whole) - 1)]

    def bad_crc(self) -> bytes:
        data = bytearray(self.frame())
        data[-1 - self.rng.randint(0, 1)] ^= self.rng.randint(1, 255)
        return bytes(data)

    def random_message(self):
        cls = self.rng.choice(self.classes)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        args = [self.value(name, ftype, lengths[name]) for name, ftype in zip(cls.fieldnames, cls.fieldtypes)]
        msg = cls(*args)
        if cls.msgname in STATEFUL_MESSAGES and not self.unsafe and hasattr(msg, "target_system"):
            msg.target_system = self.rng.choice([s for s in (2, 42, 255) if s != VEHICLE_SYSID])
        if cls.msgname in ("COMMAND_LONG", "COMMAND_INT") and not self.unsafe:
            msg.target_system = VEHICLE_SYSID           # commands reach the vehicle, but harmless ones
            msg.command = self.safe_command()
        return msg

    def request(self):
        return self.rng.choice(self.requests)()

    def safe_command(self) -> int:
        if self.rng.random() < 0.5:
            return self.rng.choice(REQUEST_COMMANDS)
        while True:
            command = self.rng.randint(0, INT_RANGES["uint16_t"][1])
            if command not in STATEFUL_COMMANDS:
                return command

    # fields
    def value(self, name: str, ftype: str, length: int):
        if ftype == "char":
            return self.rng.randbytes(self.rng.randint(0, max(1, length)))
        if length:
            return [self.scalar(name, ftype) for _ in range(length)]
        return self.scalar(name, ftype)

    def scalar(self, name: str, ftype: str):
        if name == "target_system":
            return self.rng.choice((0, VEHICLE_SYSID, VEHICLE_SYSID, self.rng.randint(2, 255)))
        if ftype in ("float", "double"):
            if self.rng.random() < 0.5:
                return self.rng.choice(EXTREME_FLOATS)
            return self.rng.uniform(-1e6, 1e6)
        lo, hi = INT_RANGES[ftype]
        if self.rng.random() < 0.5:
            return self.rng.choice((lo, hi, 0, 1, max(lo, -1)))      # limits: huge counts, ids, indices
        return self.rng.randint(lo, hi)


def parse_mix(text: str) -> dict[str, float]:
    """'garbage=15,request=25' -> weights (unknown kinds raise ValueError)."""
    mix = {}
    for part in text.split(","):
        kind, _, weight = part.partition("=")
        if kind.strip() not in KINDS:
            raise ValueError(f"unknown kind {kind!r}; kinds: {', '.join(KINDS)}")
        mix[kind.strip()] = float(weight)
    return mix


def generate(count: int, seed: int = 0, mix: dict[str, float] | None = None,
             unsafe: bool = False) -> list[tuple[str, bytes]]:
    """``count`` (kind, datagram) pairs, deterministic for a seed."""
    rng = random.Random(seed)
    gen = _Generator(rng, unsafe)
    mix = mix or DEFAULT_MIX
    kinds = rng.choices(list(mix), weights=list(mix.values()), k=count)
    return [(kind, gen.kind_makers[kind]()) for kind in kinds]


def blast(datagrams: list[bytes], targets: list[tuple[str, int]], rate: float = 0.0) -> dict:
    """Send the datagrams round-robin to the targets at ``rate`` per second (0: flat out)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    period = 1.0 / rate if rate > 0 else 0.0
    errors = 0
    cpu0 = os.times()
    t0 = time.perf_counter()
    n_targets = len(targets)
    for i, data in enumerate(datagrams):
        if period and i % 16 == 0:                 # pace in batches: sleep() is coarse
            ahead = t0 + i * period - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        try:
            sock.sendto(data, targets[i % n_targets])
        except OSError:
            errors += 1
    elapsed = time.perf_counter() - t0
    sock.close()
    cpu1 = os.times()
    return {"sent": len(datagrams) - errors, "send_errors": errors, "elapsed_s": elapsed,
            "cpu_s": cpu1.user + cpu1.system - cpu0.user - cpu0.system,
            "rate_per_s": len(datagrams) / max(elapsed, 1e-9)}


def _sender(args: dict, ready, go, results) -> None:
    """Child process: generate, wait for the go, blast, report."""
    if args["cpu"] is not None:
        os.sched_setaffinity(0, {args["cpu"]})
    pairs = generate(args["count"], args["seed"], args["mix"], args["unsafe"])
    targets = args["targets"]
    if args["sink"]:
        # The control: the same sends to a socket of our own that nobody reads, so the kernel drops
        # them. What the loop suffers then is the sender's own CPU, not the bridge's work.
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sink.bind(("127.0.0.1", 0))
        targets = [sink.getsockname()]
    ready.set()
    go.wait()
    stats = blast([d for _, d in pairs], targets, args["rate"])
    stats["kinds"] = dict(Counter(kind for kind, _ in pairs))
    results.put(stats)


def _decoy_bridge(code_root: str, ports: list[int], ready, stop) -> None:
    """Child process: a MavlinkBridge alone (no loop), on its own ports. Flooding it instead of the
    vehicle estimates what a bridge in a process of its own would cost the loop: the same parsing
    and answering, on the same cores, but not under the loop's GIL."""
    sys.path.insert(0, code_root)
    from flightstack.navigation import Commander, CommanderParams
    from mavlink_bridge.bridge import LinkConfig, MavlinkBridge
    from mavlink_bridge.params import MAV_PARAM_TYPE_REAL32, Param, ParamTable
    params = ParamTable()
    for i in range(23):                                    # as many as the served vehicle has
        params.add(Param(f"DECOY_{i}", MAV_PARAM_TYPE_REAL32, float(i), 0.0, 100.0, "", "decoy"))
    bridge = MavlinkBridge(Commander(0.002, CommanderParams()), params, lambda: None,
                           [LinkConfig(f"decoy{i}", port, port + 1) for i, port in enumerate(ports)])
    bridge.start()
    ready.set()
    stop.wait()
    bridge.stop()


# -- the normal ground station ------------------------------------------------------------------
class GroundStation:
    """A pymavlink ground station on one link, timing each protocol's answer."""

    def __init__(self, port: int, source_system: int = 255, signing_key: bytes | None = None) -> None:
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                               dialect="common")
        self.conn.target_system, self.conn.target_component = VEHICLE_SYSID, 1
        if signing_key is not None:      # sign, and take only the vehicle's verified packets
            self.conn.setup_signing(signing_key, sign_outgoing=True)

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def _time(self, send, msg_type: str, condition, deadline: float) -> float | None:
        self.drain()
        t0 = time.monotonic()
        send()
        end = t0 + deadline
        while time.monotonic() < end:
            msg = self.conn.recv_match(type=msg_type, blocking=True, timeout=max(0.001, end - time.monotonic()))
            if msg is not None and condition(msg):
                return time.monotonic() - t0
        return None

    def probe(self, heartbeat_period: float = 1.0) -> dict[str, float | None]:
        """Seconds to each protocol's answer (None: none in time). The GCS heartbeat goes first: the
        link answers whoever wrote to it last, and during a flood that was the attacker."""
        mav = self.conn.mav
        hb = self._time(lambda: mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0),
                        "HEARTBEAT", lambda m: m.get_srcSystem() == VEHICLE_SYSID,
                        heartbeat_period + HEARTBEAT_SLACK_S)
        return {
            "heartbeat": hb,
            "param_request_read": self._time(
                lambda: mav.param_request_read_send(VEHICLE_SYSID, 1, b"CTL_POS_P", -1), "PARAM_VALUE",
                lambda m: m.param_id == "CTL_POS_P", ANSWER_DEADLINE_S),
            "mission_request_list": self._time(
                lambda: mav.mission_request_list_send(VEHICLE_SYSID, 1, ML.MAV_MISSION_TYPE_MISSION),
                "MISSION_COUNT", lambda m: True, ANSWER_DEADLINE_S),
            "command_long": self._time(
                lambda: mav.command_long_send(VEHICLE_SYSID, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                                              ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
                "AUTOPILOT_VERSION", lambda m: True, ANSWER_DEADLINE_S),
        }

    def command(self, cmd: int, *params: float) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()
        self.conn.mav.command_long_send(VEHICLE_SYSID, 1, cmd, 0, *p)
        ack = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0)
        return None if ack is None else ack.result

    def close(self) -> None:
        self.conn.close()


def probes_ok(probes: dict) -> bool:
    return all(v is not None for link in probes.values() for v in link.values())


# -- vehicles -----------------------------------------------------------------------------------
class InProcessVehicle:
    """SitlServer in this process: perf counters and motor commands are read directly."""

    def __init__(self, allocator: str, code_root: Path | None, bridge: str = "thread", signing_key: str | None = None,
                 signed_only: bool = False) -> None:
        from flightstack.vehicle.params import load_vehicle
        from mavlink_bridge.client import free_udp_ports
        from sitl.serve import ServeConfig, SitlServer
        gcs, gcs_local, api, api_local = free_udp_ports(4)
        self.tmp = tempfile.mkdtemp(prefix="fuzz_mavlink_")
        cfg = ServeConfig(allocator=allocator, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api,
                          api_local_port=api_local, tlog=str(Path(self.tmp) / "fuzz.tlog"),
                          signing_key=signing_key, signed_only=signed_only,
                          **({} if bridge == "thread" else {"bridge": bridge}))   # older checkouts: no bridge field
        self.server = SitlServer(load_vehicle(), cfg)
        self.server.start()
        self.ports = {"gcs": (gcs, gcs_local), "api": (api, api_local)}
        self.code = str(Path(sys.modules["mavlink_bridge"].__file__).parents[1])

    def counters(self) -> dict:
        return dict(self.server.bridge.counters)

    def thread_cpu(self) -> dict[str, float]:
        """CPU seconds so far of the bridge and loop threads (Linux): the bridge's is, near enough,
        the time it held the GIL, a number other load on the machine does not perturb."""
        threads = {"bridge": getattr(self.server.bridge, "_thread", None), "loop": self.server._loop_thread}
        return {name: _thread_cpu_s(t.native_id) for name, t in threads.items() if t is not None}

    def perf_mark(self) -> dict:
        s = self.server
        return {"ticks": s.tick, "overruns": s.clock.overruns, "tick_samples": s.stack.perf.count("tick")}

    def perf_window(self, a: dict, b: dict) -> dict:
        import numpy as np
        perf = self.server.stack.perf
        kept = perf.samples("tick")
        first = perf.count("tick") - kept.size              # the absolute number of kept[0]
        samples = kept[max(0, a["tick_samples"] - first):max(0, b["tick_samples"] - first)] * 1e3
        if samples.size == 0:
            samples = np.zeros(1)
        return {"ticks": b["ticks"] - a["ticks"], "overruns": b["overruns"] - a["overruns"],
                "tick_p50_ms": float(np.percentile(samples, 50)), "tick_p99_ms": float(np.percentile(samples, 99)),
                "tick_max_ms": float(samples.max())}

    def motors(self) -> tuple[float, float, bool] | None:
        """(min, max, within [0, thrust_max] and finite) of the latest motor command."""
        import numpy as np
        snap = self.server.telemetry()
        if snap is None:
            return None
        u = snap.thrust_command
        ok = bool(np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= self.server.vehicle.thrust_max))
        return float(np.min(u)), float(np.max(u)), ok

    def stop(self) -> dict:
        self.server.stop()
        return {"overruns_total": self.server.clock.overruns, "ticks_total": self.server.tick}


class SubprocessVehicle:
    """``python -m sitl serve`` in a child process: overruns come from its exit line."""

    def __init__(self, allocator: str, code_root: Path | None, bridge: str = "thread") -> None:
        from mavlink_bridge.client import free_udp_ports
        gcs, gcs_local, api, api_local = free_udp_ports(4)
        self.tmp = tempfile.mkdtemp(prefix="fuzz_mavlink_")
        cwd = str(code_root or ROOT)
        env = dict(os.environ, PYTHONPATH=cwd)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", "serve", "--allocator", allocator, "--quiet", "--bridge", bridge,
             "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local), "--api-port", str(api),
             "--api-local-port", str(api_local), "--tlog", str(Path(self.tmp) / "fuzz.tlog")],
            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.ports = {"gcs": (gcs, gcs_local), "api": (api, api_local)}
        self.code = cwd

    def counters(self) -> dict:
        return {}

    def thread_cpu(self) -> dict[str, float]:
        return {}

    def perf_mark(self) -> dict:
        return {}

    def perf_window(self, a: dict, b: dict) -> dict:
        return {}

    def motors(self):
        return None

    def stop(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=30)
        overruns = re.search(r"tick overruns (\d+)", out)
        bridge = re.search(r"bridge (\{.*?\}); tlog", out)
        return {"overruns_total": int(overruns.group(1)) if overruns else None,
                "bridge_counters_at_exit": ast.literal_eval(bridge.group(1)) if bridge else None}


class ExternalVehicle(SubprocessVehicle):
    """A vehicle already serving on the default ports (``python -m sitl serve``)."""

    def __init__(self, allocator: str, code_root: Path | None, bridge: str = "thread") -> None:
        self.ports = {"gcs": (14550, 18570), "api": (14540, 14580)}
        self.code = None

    def stop(self) -> dict:
        return {}


VEHICLES = {"inprocess": InProcessVehicle, "subprocess": SubprocessVehicle, "none": ExternalVehicle}


def take_off(gcs: GroundStation, timeout: float = 120.0) -> bool:
    """Arm and take off to TAKEOFF_ALTITUDE_M over MAVLink; True once there."""
    from flightstack.model import frames
    deadline = time.monotonic() + timeout
    while gcs.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0) is None:
        if time.monotonic() > deadline:
            return False
    if gcs.command(ML.MAV_CMD_COMPONENT_ARM_DISARM, 1) != ML.MAV_RESULT_ACCEPTED:
        return False
    if gcs.command(ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                   frames.HOME_ALT_M + TAKEOFF_ALTITUDE_M) != ML.MAV_RESULT_ACCEPTED:
        return False
    while time.monotonic() < deadline:
        pos = gcs.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
        if pos is not None and abs(pos.z + TAKEOFF_ALTITUDE_M) < 0.05 and abs(pos.vz) < 0.05:
            return True
    return False


def _tx(counters: dict) -> int:
    return counters.get("tx_packets", 0)


def cpu_mark() -> tuple[float, float]:
    """(busy CPU seconds of the whole machine, CPU seconds of this process and its reaped children)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]
    t = os.times()
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK"), t.user + t.system


class GcPauses:
    """Garbage-collector pauses in this process: a collection stops every thread, the loop's too."""

    def __init__(self) -> None:
        import gc
        self.pauses: list[tuple[int, float]] = []
        self._t0 = 0.0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses.append((info["generation"], time.perf_counter() - self._t0))

    def summary(self, since: int) -> dict:
        p = self.pauses[since:]
        return {"collections": len(p), "gen2": sum(1 for g, _ in p if g == 2),
                "max_ms": max((d for _, d in p), default=0.0) * 1e3, "total_ms": sum(d for _, d in p) * 1e3}


def _thread_cpu_s(native_id: int) -> float:
    fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")      # utime + stime


def sender_cpu(requested: int | None) -> int | None:
    """The CPU for the sender: the last one (the loop is pinned to the first), unless told."""
    if requested is not None:
        return None if requested < 0 else requested
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if len(allowed) > 1 else None


def run(args: argparse.Namespace) -> dict:
    ctx = multiprocessing.get_context("spawn")       # no fork of a process with a running loop thread
    gc_pauses = GcPauses()
    signing = {"signing_key": args.signing_key, "signed_only": args.signed_only} if args.signing_key else {}
    vehicle = VEHICLES[args.serve](args.allocator, Path(args.code_root) if args.code_root else None, args.bridge,
                                   **signing)
    key = Path(args.signing_key).read_bytes()[:32] if args.signing_key else None
    ready, go, results = ctx.Event(), ctx.Event(), ctx.Queue()
    targets = [("127.0.0.1", local) for _, local in vehicle.ports.values()]
    decoy = None
    if args.decoy_bridge:
        from mavlink_bridge.client import free_udp_ports
        decoy_ports = free_udp_ports(2)
        decoy_ready, decoy_stop = ctx.Event(), ctx.Event()
        decoy = ctx.Process(target=_decoy_bridge, args=(vehicle.code or str(ROOT), decoy_ports, decoy_ready, decoy_stop),
                            daemon=True)
        decoy.start()
        decoy_ready.wait(timeout=120)
        targets = [("127.0.0.1", port) for port in decoy_ports]
    sender = ctx.Process(target=_sender, args=(
        {"count": args.count, "seed": args.seed, "mix": args.mix, "unsafe": args.unsafe,
         "targets": targets, "rate": args.rate, "sink": args.sink, "cpu": sender_cpu(args.sender_cpu)},
        ready, go, results), daemon=True)
    sender.start()
    stations = {name: GroundStation(remote, 255 - i, key) for i, (name, (remote, _)) in enumerate(vehicle.ports.items())}
    summary: dict = {"code": vehicle.code, "allocator": args.allocator, "serve": args.serve,
                     "decoy_bridge": args.decoy_bridge, "sink": args.sink,
                     "count": args.count, "rate_requested": args.rate, "seed": args.seed, "unsafe": args.unsafe}
    failures = []
    try:
        if not take_off(stations["gcs"]):
            failures.append("take-off failed")
        for st in stations.values():                # the API client says hello, so its link answers it
            st.conn.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        summary["before_flood"] = {name: st.probe() for name, st in stations.items()}
        ready.wait(timeout=600)
        base0 = vehicle.perf_mark()
        time.sleep(args.baseline)
        base1 = vehicle.perf_mark()
        counters0 = vehicle.counters()
        motors = []
        cpu0 = cpu_mark()
        threads0 = vehicle.thread_cpu()
        gc0 = len(gc_pauses.pauses)
        go.set()
        while sender.is_alive() and results.empty():
            m = vehicle.motors()
            if m is not None:
                motors.append(m)
            time.sleep(0.02)
        stats = results.get(timeout=600)
        cpu1 = cpu_mark()
        # The probes start the moment the last datagram is sent: the bridge may still be working off
        # what the kernel queued, and the answer times include that.
        summary["after_flood"] = {name: st.probe() for name, st in stations.items()}
        flood1 = vehicle.perf_mark()
        threads1 = vehicle.thread_cpu()
        time.sleep(args.baseline)
        after1 = vehicle.perf_mark()
        counters1 = vehicle.counters()
        summary["sent"] = stats
        # CPU used by neither this process nor the sender during the flood (another benchmark on
        # the machine): a large share means the numbers are perturbed and should be repeated.
        summary["foreign_cpu_s_during_flood"] = max(0.0, (cpu1[0] - cpu0[0]) - (cpu1[1] - cpu0[1])
                                                    - stats["cpu_s"])
        summary["gc_flood"] = gc_pauses.summary(gc0)
        summary["thread_cpu_s_flood"] = {k: threads1[k] - threads0[k] for k in threads1}   # flood and probes
        summary["perf_baseline"] = vehicle.perf_window(base0, base1)
        summary["perf_flood"] = vehicle.perf_window(base1, flood1)       # flood and probes
        summary["perf_after_flood"] = vehicle.perf_window(flood1, after1)
        delta = {k: counters1.get(k, 0) - counters0.get(k, 0) for k in sorted(set(counters1) | set(counters0))}
        summary["bridge_counters_flood"] = delta
        summary["bridge_counters"] = counters1
        if counters1:
            # Telemetry goes on meanwhile; the window is the flood, the probes and one baseline.
            window = stats["elapsed_s"] + sum(filter(None, (v for link in summary["after_flood"].values()
                                                             for v in link.values()))) + args.baseline
            summary["window_s"] = window
            summary["packets_out_per_packet_sent"] = _tx(delta) / max(1, stats["sent"])
            received = delta.get("rx_datagrams", 0) + delta.get("rx_dropped_budget", 0)
            summary["packets_out_per_datagram_received"] = _tx(delta) / max(1, received)
        if motors:
            summary["motors"] = {"min": min(m[0] for m in motors), "max": max(m[1] for m in motors),
                                 "samples": len(motors), "in_bounds": all(m[2] for m in motors)}
            if not summary["motors"]["in_bounds"]:
                failures.append("motor command out of bounds")
        if not probes_ok(summary["after_flood"]):
            failures.append("a protocol did not answer in time after the flood")
        loop = summary["perf_after_flood"]
        if loop and loop["ticks"] <= 0:
            failures.append("the loop stopped")
        if args.max_overruns is not None and summary["perf_flood"].get("overruns", 0) > args.max_overruns:
            failures.append(f"tick overruns {summary['perf_flood']['overruns']} > {args.max_overruns}")
    finally:
        go.set()
        sender.join(timeout=10)
        if decoy is not None:
            decoy_stop.set()
            decoy.join(timeout=10)
        for st in stations.values():
            st.close()
        summary["vehicle"] = vehicle.stop()
    summary["failures"] = failures
    summary["ok"] = not failures
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=100_000, help="datagrams to send")
    ap.add_argument("--rate", type=float, default=0.0, help="datagrams per second (0: as fast as possible)")
    ap.add_argument("--allocator", choices=("mbno", "cilqr"), default="mbno")
    ap.add_argument("--serve", choices=tuple(VEHICLES), default="inprocess")
    ap.add_argument("--bridge", choices=("thread", "process"), default="thread",
                    help="the served vehicle's MAVLink bridge: a thread of its process, or a process of its own")
    ap.add_argument("--mix", default=",".join(f"{k}={v}" for k, v in DEFAULT_MIX.items()))
    ap.add_argument("--unsafe", action="store_true", help="also send state-changing messages to the vehicle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline", type=float, default=5.0, help="seconds of flight measured before the flood")
    ap.add_argument("--max-overruns", type=int, default=None, help="fail above this many tick overruns in the flood")
    ap.add_argument("--json", default=None, help="also write the summary here")
    ap.add_argument("--sink", action="store_true",
                    help="control run: send to an unread socket of the sender's instead of the vehicle")
    ap.add_argument("--decoy-bridge", action="store_true",
                    help="flood a bridge alone in a process of its own instead of the vehicle (what a bridge "
                         "process would cost the loop)")
    ap.add_argument("--sender-cpu", type=int, default=None,
                    help="pin the sender to this CPU (default: the last; the loop has the first; -1: unpinned)")
    ap.add_argument("--code-root", default=None, help="import the flight stack from this checkout")
    ap.add_argument("--signing-key", default=None, metavar="FILE",
                    help="serve with MAVLink 2 signing (--serve inprocess); the ground stations sign, the fuzz does not")
    ap.add_argument("--signed-only", action="store_true", help="with --signing-key: reject unsigned packets")
    args = ap.parse_args(argv)
    try:
        args.mix = parse_mix(args.mix)
    except ValueError as exc:
        print(f"error: --mix: {exc}", file=sys.stderr)
        return 2
    if args.count < 1 or args.rate < 0:
        print("error: --count must be >= 1 and --rate >= 0", file=sys.stderr)
        return 2
    if (args.signing_key or args.signed_only) and (args.serve != "inprocess" or not args.signing_key):
        print("error: --signing-key works with --serve inprocess; --signed-only needs it", file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(args.code_root).resolve() if args.code_root else ROOT))
    summary = run(args)
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

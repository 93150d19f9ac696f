"""The MAVLink bridge: UDP links to ground stations, telemetry out, commands and setpoints in.

Runs in its own thread, never in the 500 Hz tick: it reads the loop's latest
:class:`~flightstack.messages.TelemetrySnapshot` (a reference swap) and calls the commander's
thread-safe command methods. Links follow PX4 SITL: the ground-station link sends to UDP 14550,
the API (offboard) link to 14540, and each answers whoever last wrote to it.

Every input is checked before it reaches the flight stack: packets that do not parse (garbage,
truncated, bad CRC), messages for another system, non-finite fields and setpoints outside the flight
envelope are rejected, counted in :attr:`MavlinkBridge.counters`, and answered with a COMMAND_ACK or
STATUSTEXT where the protocol has one.

A flood cannot starve the loop nor make the vehicle flood back: each bridge iteration parses at most
``rx_budget`` datagrams per link and reads the excess without parsing it (``rx_dropped_budget``);
answers (everything but the telemetry streams) go through a token bucket per link
(``tx_answers_suppressed``), and a link has at most one PARAM_REQUEST_LIST in progress, sent paced.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.commander import Commander, NavMode, rotation_between
from flightstack.messages import TelemetrySnapshot
from flightstack.runtime.perf import PerfCounters

from . import frames
from .mission import MissionError, to_mission
from .modes import FlightMode
from .params import ParamError, ParamTable, decode_value, encode_value
from .tlog import TlogWriter

ML = mavlink
FORCE_MAGIC = 21196

#: Default telemetry rates [Hz] per message (SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM change them).
DEFAULT_RATES = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 20.0, "LOCAL_POSITION_NED": 20.0, "GLOBAL_POSITION_INT": 10.0,
    "HOME_POSITION": 0.5, "ACTUATOR_OUTPUT_STATUS": 10.0, "MISSION_CURRENT": 1.0,
}
MESSAGE_IDS = {name: getattr(ML, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES}
MESSAGE_NAMES = {msg_id: name for name, msg_id in MESSAGE_IDS.items()}
#: Stream rates a client may ask for [Hz]: REQUEST_DATA_STREAM's rate is a uint16 and must not make
#: the telemetry a flood of its own; without heartbeats ground stations declare the link lost.
MAX_STREAM_RATE = 250.0
MIN_STREAM_RATES = {"HEARTBEAT": DEFAULT_RATES["HEARTBEAT"]}
#: REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) -> messages.
DATA_STREAMS = {
    1: ["SYS_STATUS", "EXTENDED_SYS_STATE"],               # RAW_SENSORS (nearest PX4 has)
    2: ["SYS_STATUS", "EXTENDED_SYS_STATE", "MISSION_CURRENT"],   # EXTENDED_STATUS
    3: ["ACTUATOR_OUTPUT_STATUS"],                          # RC_CHANNELS
    6: ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"],       # POSITION
    10: ["ATTITUDE", "ATTITUDE_QUATERNION"],                # EXTRA1
    11: ["HOME_POSITION"],                                  # EXTRA2
}

#: Datagrams parsed per link per bridge iteration. Parsing and dispatch cost 10-50 us of Python each,
#: holding the GIL the 500 Hz loop needs: 64 bound an iteration's work to a few ms however hard a
#: link is flooded, and far exceed what a ground station sends in 5 ms (the idle iteration period).
RX_BUDGET = 64
#: Datagrams read and dropped unparsed per link per iteration beyond the budget (a recv is ~1 us);
#: bounded too, so that a sender faster than our reads cannot keep the bridge in the drain.
RX_DRAIN_MAX = 1024
#: Share of the time the bridge may work while a link is flooded (used its whole budget): it then
#: sleeps (1 / RX_FLOOD_DUTY - 1) times as long as the iteration worked, at least RX_FLOOD_PAUSE.
#: Otherwise a flood keeps select() returning at once and the bridge parses without pause, holding
#: the GIL the loop needs. Measured at 16,000 datagrams/s: the bridge thread used 2.4 s of CPU in
#: 7.5 s with the budget alone, 1.2 s with a budget of 16; the duty cycle bounds it whatever the
#: budget, and a flooded link still gets thousands of datagrams per second parsed.
RX_FLOOD_DUTY = 0.2
RX_FLOOD_PAUSE = 0.004
#: Kernel receive buffer per link [bytes]. Linux doubles it and charges a datagram its buffer's true
#: size (~1 KiB on loopback): 100-160 datagrams fit, about two budgets, enough for a ground station's
#: burst at connect. The default (208 KiB here, up to rmem_max elsewhere) would queue thousands of
#: datagrams of a flood, each answered long after its sender gave up; what does not fit is dropped
#: by the kernel at no cost to us.
RX_SOCKET_BUFFER = 64 * 1024
RX_MAX_DATAGRAM = 65535
#: Answers per link (acks, parameter values, mission items, STATUSTEXTs about a request, ...):
#: bursts of ANSWER_BURST, ANSWER_RATE per second sustained. A ground station's connect (version,
#: parameter list, mission download) fits in the burst; a flood of requests gets at most this much
#: back, and MAVLink's request protocols retry what was suppressed.
ANSWER_BURST = 100
ANSWER_RATE = 200.0
#: PARAM_VALUEs of a list in progress sent per link per iteration: a list is paced over a few
#: iterations rather than sent at once, and waits for answer tokens rather than losing values.
PARAM_LIST_BATCH = 4
#: pymavlink's names for a bad packet (MAVLink_bad_data.reason) -> counter; others: rx_undecodable.
BAD_DATA_COUNTERS = (("Bad prefix", "rx_garbage"), ("invalid MAVLink CRC", "rx_bad_crc"))

NAV_TO_FLIGHT = {nav: next(fm for fm in FlightMode if fm.px4_name == nav.value) for nav in NavMode}
FLIGHT_TO_NAV = {fm: nav for nav, fm in NAV_TO_FLIGHT.items()}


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
class _Link:
    config: LinkConfig
    sock: socket.socket
    mav: mavlink.MAVLink
    remote: tuple
    answers: TokenBucket
    last_rx: float = 0.0
    param_list: int | None = None          # index of the next PARAM_VALUE of a list in progress


@dataclass
class _Upload:
    link: _Link
    count: int
    items: list = field(default_factory=list)
    next_seq: int = 0
    last_request: float = 0.0
    retries: int = 0


def parse_datagram(parser: mavlink.MAVLink, data: bytes) -> tuple[list, bool]:
    """The packets of one UDP datagram, and whether it ended inside a packet (truncated).

    A datagram carries whole packets, so each is parsed afresh: pymavlink's parser keeps a partial
    packet across calls, and a truncated datagram would otherwise take the start of the next (valid)
    one as the rest of its own and lose it. The reset sets what ``MAVLink.__init__`` sets.
    """
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    msgs = parser.parse_buffer(data) or []
    return msgs, parser.buf_len() > 0


class MavlinkBridge:
    """Args:
        commander: the served vehicle's commander (thread-safe command methods).
        params: the parameter table.
        telemetry: callable returning the latest TelemetrySnapshot (or None before the first tick).
        links: UDP links.
        sysid, compid: our MAVLink address.
        tlog_path: where to write the .tlog (None: no log).
        thrust_max: N, to normalize ACTUATOR_OUTPUT_STATUS to [0, 1].
        rx_budget: datagrams parsed per link per iteration (the rest are dropped unparsed).
        answer_rate, answer_burst: the token bucket of each link's answers [packets/s, packets].
    """

    def __init__(self, commander: Commander, params: ParamTable, telemetry: Callable[[], TelemetrySnapshot | None],
                 links: list[LinkConfig], sysid: int = 1, compid: int = 1, tlog_path=None,
                 thrust_max: float = 1.0, rx_budget: int = RX_BUDGET, answer_rate: float = ANSWER_RATE,
                 answer_burst: float = ANSWER_BURST) -> None:
        self.commander = commander
        self.params = params
        self.telemetry = telemetry
        self.sysid, self.compid = sysid, compid
        self.thrust_max = thrust_max
        self.rx_budget = rx_budget
        self._drain_buffer = bytearray(RX_MAX_DATAGRAM)       # excess datagrams land here, unparsed
        self.counters: Counter[str] = Counter()
        self.perf = PerfCounters(("bridge_work",))     # time of each bridge iteration's work [s]
        self.tlog = TlogWriter(tlog_path) if tlog_path else None
        self.rates = {name: rate for name, rate in DEFAULT_RATES.items()}
        self._next_due = {name: 0.0 for name in self.rates}
        self._start = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mission_items: list = []           # as received, for download
        self._upload: _Upload | None = None
        self._last_mission_current = -1
        self._last_attitude_setpoint = -math.inf      # monotonic time of the last SET_ATTITUDE_TARGET
        self.links: list[_Link] = []
        for cfg in links:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RX_SOCKET_BUFFER)
            sock.bind((cfg.bind_host, cfg.local_port))
            sock.setblocking(False)
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            mav.robust_parsing = True
            self.links.append(_Link(cfg, sock, mav, (cfg.remote_host, cfg.remote_port),
                                    TokenBucket(answer_rate, answer_burst)))

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-bridge", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for link in self.links:
            link.sock.close()
        if self.tlog is not None:
            self.tlog.close()

    def _run(self) -> None:
        last_flush = time.monotonic()
        socks = [link.sock for link in self.links]
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select(socks, [], [], 0.005)
            except (OSError, ValueError):
                break
            work_start = time.perf_counter()
            saturated = False
            for sock in readable:
                saturated |= self._receive(next(link for link in self.links if link.sock is sock))
            now = time.monotonic()
            try:
                self._send_due_telemetry(now)
                self._continue_param_lists()
                self._forward_commander_news()
                self._upload_timeouts(now)
            except Exception as exc:  # noqa: BLE001: the bridge must outlive any one bad message
                self.counters["bridge_errors"] += 1
                self._statustext(f"bridge error: {type(exc).__name__}", ML.MAV_SEVERITY_ERROR)
            if self.tlog is not None and now - last_flush > 1.0:
                self.tlog.flush()
                last_flush = now
            work = time.perf_counter() - work_start
            self.perf.record(0, work)
            if saturated:
                self._stop.wait(max(RX_FLOOD_PAUSE, work * (1.0 / RX_FLOOD_DUTY - 1.0)))

    # -- I/O -----------------------------------------------------------------------------------
    def _send(self, link: _Link, msg) -> None:
        try:
            buf = msg.pack(link.mav)
            link.sock.sendto(buf, link.remote)
        except OSError:
            self.counters["tx_errors"] += 1
            return
        self.counters["tx_packets"] += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    def _broadcast(self, msg) -> None:
        for link in self.links:
            self._send(link, msg)

    def _answer(self, link: _Link, msg) -> None:
        """Send an answer to a request, if the link's answer budget allows (telemetry is not one)."""
        if not link.answers.take():
            self.counters["tx_answers_suppressed"] += 1
            return
        self.counters["tx_answers"] += 1
        self._send(link, msg)

    def _receive(self, link: _Link) -> bool:
        """Parse up to ``rx_budget`` datagrams, then read and drop what else is queued. True when
        the budget was used up (the link is flooded)."""
        for _ in range(self.rx_budget):
            try:
                data, addr = link.sock.recvfrom(RX_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                self.counters["rx_errors"] += 1
                return False
            self.counters["rx_datagrams"] += 1
            self._datagram(link, data, addr)
        self._drop_excess(link)
        return True

    def _drop_excess(self, link: _Link) -> None:
        dropped = 0
        try:
            while dropped < RX_DRAIN_MAX:
                link.sock.recv_into(self._drain_buffer)
                dropped += 1
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.counters["rx_errors"] += 1
        self.counters["rx_dropped_budget"] += dropped

    def _malformed(self, counter: str) -> None:
        self.counters["rx_malformed"] += 1
        self.counters[counter] += 1

    def _datagram(self, link: _Link, data: bytes, addr: tuple) -> None:
        if self.tlog is not None:
            self.tlog.write(data)
        try:
            msgs, truncated = parse_datagram(link.mav, data)
        except Exception:  # noqa: BLE001: pymavlink raises on some malformed input
            return self._malformed("rx_undecodable")
        good = False
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._malformed(next((c for prefix, c in BAD_DATA_COUNTERS if msg.reason.startswith(prefix)),
                                     "rx_undecodable"))
            elif isinstance(msg, mavlink.MAVLink_unknown):
                # An id outside the dialect: its CRC cannot be checked, so it may well be garbage.
                self._malformed("rx_unknown_id")
            else:
                good = True
                self._dispatch(link, msg)
        if truncated:
            self._malformed("rx_truncated")
        if good:
            link.remote = addr
            link.last_rx = time.monotonic()

    def _dispatch(self, link: _Link, msg) -> None:
        self.counters["rx_messages"] += 1
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.sysid):
            self.counters["rx_other_system"] += 1
            return
        handler = getattr(self, f"_on_{msg.get_type().lower()}", None)
        if handler is None:
            self.counters["rx_unhandled"] += 1
            return
        try:
            handler(link, msg)
        except Exception as exc:  # noqa: BLE001
            self.counters["rx_handler_errors"] += 1
            self._statustext(f"rejected {msg.get_type()}: {type(exc).__name__}", ML.MAV_SEVERITY_WARNING, link)

    def _statustext(self, text: str, severity: int = ML.MAV_SEVERITY_INFO, link: _Link | None = None) -> None:
        """To every link (news of the vehicle), or to one as an answer (about its request)."""
        msg = ML.MAVLink_statustext_message(severity, text[:50].encode())
        if link is None:
            self._broadcast(msg)
        else:
            self._answer(link, msg)

    # -- telemetry -----------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._start) * 1000) & 0xFFFFFFFF

    def _send_due_telemetry(self, now: float) -> None:
        snap = self.telemetry()
        for name, rate in self.rates.items():
            if rate <= 0 or now < self._next_due[name]:
                continue
            self._next_due[name] = now + 1.0 / rate
            msg = self._telemetry_message(name, snap)
            if msg is not None:
                self._broadcast(msg)

    def _heartbeat(self, snap: TelemetrySnapshot | None):
        armed = bool(snap and snap.armed)
        mode = NAV_TO_FLIGHT[NavMode(snap.mode)] if snap else FlightMode.POSCTL
        base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ML.MAV_MODE_FLAG_STABILIZE_ENABLED
        if armed:
            base |= ML.MAV_MODE_FLAG_SAFETY_ARMED
        state = ML.MAV_STATE_ACTIVE if armed else ML.MAV_STATE_STANDBY
        return ML.MAVLink_heartbeat_message(ML.MAV_TYPE_OCTOROTOR, ML.MAV_AUTOPILOT_PX4, base, mode.custom_mode, state, 3)

    def _telemetry_message(self, name: str, snap: TelemetrySnapshot | None):
        if name == "HEARTBEAT":
            return self._heartbeat(snap)
        if name == "HOME_POSITION":
            lat, lon, alt = frames.local_to_global(self.commander.home)
            return ML.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                                    *frames.enu_to_ned(self.commander.home), [1, 0, 0, 0],
                                                    0, 0, 0, int(time.time() * 1e6))
        if snap is None:
            return None
        t_ms = int(snap.time_s * 1000) & 0xFFFFFFFF
        if name == "SYS_STATUS":
            sensors = 0x1 | 0x2 | 0x4 | 0x8 | 0x20
            load = int(min(1000, snap.tick_compute_s / 0.002 * 1000))
            return ML.MAVLink_sys_status_message(sensors, sensors, sensors, load, 16000, -1, 100, 0,
                                                 self.counters["rx_malformed"] & 0xFFFF, 0, 0, 0, 0)
        if name == "EXTENDED_SYS_STATE":
            if snap.landed:
                landed = ML.MAV_LANDED_STATE_ON_GROUND
            elif snap.mode == NavMode.TAKEOFF.value:
                landed = ML.MAV_LANDED_STATE_TAKEOFF
            elif snap.mode == NavMode.LAND.value:
                landed = ML.MAV_LANDED_STATE_LANDING
            else:
                landed = ML.MAV_LANDED_STATE_IN_AIR
            return ML.MAVLink_extended_sys_state_message(ML.MAV_VTOL_STATE_UNDEFINED, landed)
        R = frames.attitude_to_ned(snap.attitude)
        w = frames.flu_to_frd(snap.angular_velocity)
        if name == "ATTITUDE":
            roll, pitch, yaw = frames.euler_zyx(R)
            return ML.MAVLink_attitude_message(t_ms, roll, pitch, yaw, *w)
        if name == "ATTITUDE_QUATERNION":
            q = frames.rotation_to_quaternion(R)
            return ML.MAVLink_attitude_quaternion_message(t_ms, *q, *w, [1.0, 0.0, 0.0, 0.0])
        p = frames.enu_to_ned(snap.position)
        v = frames.enu_to_ned(snap.velocity)
        if name == "LOCAL_POSITION_NED":
            return ML.MAVLink_local_position_ned_message(t_ms, *p, *v)
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = frames.local_to_global(snap.position)
            yaw = frames.euler_zyx(R)[2]
            return ML.MAVLink_global_position_int_message(
                t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int((snap.position[2] - self.commander.home[2]) * 1000),
                int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), int(math.degrees(yaw) % 360 * 100))
        if name == "ACTUATOR_OUTPUT_STATUS":
            outputs = [0.0] * 32
            for i, u in enumerate(snap.motor_thrust[:32]):
                outputs[i] = float(u) / self.thrust_max
            return ML.MAVLink_actuator_output_status_message(int(snap.time_s * 1e6), (1 << len(snap.motor_thrust)) - 1, outputs)
        if name == "MISSION_CURRENT":
            return self._mission_current(snap)
        return None

    def _mission_current(self, snap: TelemetrySnapshot | None):
        seq = snap.mission_current if snap else 0
        total = snap.mission_count if snap else 0
        state = ML.MISSION_STATE_NO_MISSION if total == 0 else (
            ML.MISSION_STATE_ACTIVE if snap.mode == NavMode.MISSION.value else ML.MISSION_STATE_NOT_STARTED)
        return ML.MAVLink_mission_current_message(seq, total, state, 0)

    def _autopilot_version(self):
        caps = (ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT | ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | ML.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | ML.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255          # 1.15.0 release, as PX4 encodes it
        return ML.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)

    def _forward_commander_news(self) -> None:
        events, messages = self.commander.drain()
        for text in messages:
            self._statustext(text)
        for kind, seq in events:
            if kind == "reached":
                self._broadcast(ML.MAVLink_mission_item_reached_message(seq))
        snap = self.telemetry()
        if snap is not None and snap.mission_current != self._last_mission_current:
            self._last_mission_current = snap.mission_current
            self._broadcast(self._mission_current(snap))

    # -- commands ------------------------------------------------------------------------------
    def _ack(self, link: _Link, command: int, result: int, reason: str = "") -> None:
        self._answer(link, ML.MAVLink_command_ack_message(command, result, 0, 0, 0, 0))
        if reason:
            severity = ML.MAV_SEVERITY_WARNING if result != ML.MAV_RESULT_ACCEPTED else ML.MAV_SEVERITY_INFO
            self._statustext(reason, severity, link)
        if result != ML.MAV_RESULT_ACCEPTED:
            self.counters["commands_refused"] += 1

    def _on_command_long(self, link, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(link, msg.command, params, is_int=False)

    def _on_command_int(self, link, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self._command(link, msg.command, params, is_int=True)

    def _result(self, link, command, outcome) -> None:
        if outcome.accepted:
            self._ack(link, command, ML.MAV_RESULT_ACCEPTED)
        else:
            self._ack(link, command, ML.MAV_RESULT_DENIED, outcome.reason)

    def _command(self, link, command: int, p: list, is_int: bool) -> None:
        snap = self.telemetry()
        c = self.commander
        if command == ML.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                return self._ack(link, command, ML.MAV_RESULT_DENIED, "arm: param1 must be 0 or 1")
            if p[0] == 1.0:
                estimate_ok = snap is not None and bool(np.all(np.isfinite(snap.position)))
                return self._result(link, command, c.arm(estimate_ok))
            return self._result(link, command, c.disarm(force=(p[1] == FORCE_MAGIC)))
        if command == ML.MAV_CMD_NAV_TAKEOFF:
            alt = p[6] - frames.HOME_ALT_M if math.isfinite(p[6]) else None
            return self._result(link, command, c.takeoff(alt))
        if command == ML.MAV_CMD_NAV_LAND:
            return self._result(link, command, c.land())
        if command == ML.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._result(link, command, c.rtl())
        if command == ML.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) else 0
            return self._result(link, command, c.mission_start(first))
        if command == ML.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]):
                return self._ack(link, command, ML.MAV_RESULT_DENIED, "set mode: non-finite parameters")
            return self._set_custom_mode(link, command, (int(p[1]) << 16) | (int(p[2]) << 24))
        if command == ML.MAV_CMD_DO_REPOSITION:
            lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if is_int else (p[4], p[5])
            if not all(math.isfinite(x) for x in (lat, lon, p[6])):
                return self._ack(link, command, ML.MAV_RESULT_DENIED, "reposition: position must be finite")
            target = frames.global_to_local(lat, lon, p[6] - frames.HOME_ALT_M)
            rotation = None
            if math.isfinite(p[3]) and snap is not None:
                target_R = frames.level_attitude_from_ned_yaw(math.radians(p[3]))
                rotation = rotation_between(snap.attitude, target_R)
            return self._result(link, command, c.reposition(target, rotation))
        if command == ML.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, command, p[0], p[1])
        if command == ML.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, command, p[0])
        if command == ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, command, ML.MAV_RESULT_ACCEPTED)
            return self._answer(link, self._autopilot_version())
        self._ack(link, command, ML.MAV_RESULT_UNSUPPORTED)

    def _set_custom_mode(self, link, command, custom_mode: int) -> None:
        try:
            mode = FlightMode.from_custom_mode(custom_mode)
        except ValueError as exc:
            return self._ack(link, command, ML.MAV_RESULT_DENIED, str(exc)[:50])
        self._result(link, command, self.commander.set_mode(FLIGHT_TO_NAV[mode]))

    def _on_set_mode(self, link, msg) -> None:
        self._set_custom_mode(link, ML.MAV_CMD_DO_SET_MODE, int(msg.custom_mode))

    def _set_rate(self, name: str, hz: float) -> None:
        self.rates[name] = min(MAX_STREAM_RATE, max(MIN_STREAM_RATES.get(name, 0.0), hz))
        self._next_due[name] = 0.0

    def _set_interval(self, link, command, msg_id, interval_us) -> None:
        if not math.isfinite(msg_id) or int(msg_id) not in MESSAGE_NAMES or not math.isfinite(interval_us):
            return self._ack(link, command, ML.MAV_RESULT_DENIED, f"interval: message {msg_id:g} not streamed")
        name = MESSAGE_NAMES[int(msg_id)]
        if interval_us < 0:
            self._set_rate(name, 0.0)
        elif interval_us == 0:
            self._set_rate(name, DEFAULT_RATES[name])
        else:
            self._set_rate(name, 1e6 / interval_us)
        self._ack(link, command, ML.MAV_RESULT_ACCEPTED)

    def _request_message(self, link, command, msg_id) -> None:
        if not math.isfinite(msg_id):
            return self._ack(link, command, ML.MAV_RESULT_DENIED, "request: message id not finite")
        msg_id = int(msg_id)
        if msg_id == ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            msg = self._autopilot_version()
        else:
            msg = self._telemetry_message(MESSAGE_NAMES[msg_id], self.telemetry()) if msg_id in MESSAGE_NAMES else None
        if msg is None:
            return self._ack(link, command, ML.MAV_RESULT_UNSUPPORTED)
        self._ack(link, command, ML.MAV_RESULT_ACCEPTED)
        self._answer(link, msg)

    def _on_request_data_stream(self, link, msg) -> None:
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        groups = list(DATA_STREAMS) if msg.req_stream_id == 0 else [msg.req_stream_id]
        for group in groups:
            for name in DATA_STREAMS.get(group, []):
                self._set_rate(name, rate)

    def _on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            self._answer(link, ML.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def _on_heartbeat(self, link, msg) -> None:
        self.counters["gcs_heartbeats"] += 1

    # -- offboard ------------------------------------------------------------------------------
    def _reject_setpoint(self, link, why: str) -> None:
        self.counters["setpoints_rejected"] += 1
        self._statustext(f"setpoint rejected: {why}", ML.MAV_SEVERITY_WARNING, link)

    def _on_set_position_target_local_ned(self, link, msg) -> None:
        if msg.coordinate_frame != ML.MAV_FRAME_LOCAL_NED:
            return self._reject_setpoint(link, f"frame {msg.coordinate_frame} (need LOCAL_NED)")
        mask = msg.type_mask
        position = None
        if not mask & 0b111:
            ned = np.array([msg.x, msg.y, msg.z], float)
            if not np.all(np.isfinite(ned)):
                return self._reject_setpoint(link, "position not finite")
            position = frames.ned_to_enu(ned) + self.commander.home
        attitude = None
        if not mask & 1024 and math.isfinite(msg.yaw) and self._attitude_setpoint_age() > 1.0:
            attitude = frames.level_attitude_from_ned_yaw(msg.yaw)
        elif not mask & 1024 and not math.isfinite(msg.yaw):
            return self._reject_setpoint(link, "yaw not finite")
        outcome = self.commander.offboard_setpoint(position, attitude)
        if not outcome.accepted:
            self._reject_setpoint(link, outcome.reason)

    def _attitude_setpoint_age(self) -> float:
        return time.monotonic() - self._last_attitude_setpoint

    def _on_set_attitude_target(self, link, msg) -> None:
        if msg.type_mask & 128:
            return
        q = list(msg.q)
        if not all(math.isfinite(x) for x in q):
            return self._reject_setpoint(link, "attitude quaternion not finite")
        try:
            R = frames.attitude_from_ned(frames.quaternion_to_rotation(q))
        except ValueError as exc:
            return self._reject_setpoint(link, str(exc))
        self._last_attitude_setpoint = time.monotonic()
        outcome = self.commander.offboard_setpoint(None, R)
        if not outcome.accepted:
            self._reject_setpoint(link, outcome.reason)

    # -- parameters ----------------------------------------------------------------------------
    def _param_value(self, link, name: str) -> None:
        p = self.params.get(name)
        self._answer(link, ML.MAVLink_param_value_message(name.encode(), encode_value(p.type, p.value), p.type,
                                                          len(self.params), self.params.index(name)))

    def _on_param_request_list(self, link, msg) -> None:
        if link.param_list is not None:
            # Coalesced: the list in progress will deliver every value; a flood of requests costs
            # one list, not one per request.
            self.counters["param_lists_coalesced"] += 1
            return
        link.param_list = 0

    def _continue_param_lists(self) -> None:
        names = self.params.names()
        for link in self.links:
            for _ in range(PARAM_LIST_BATCH):
                if link.param_list is None or not link.answers.ready():
                    break
                if link.param_list < len(names):
                    self._param_value(link, names[link.param_list])
                link.param_list += 1
                if link.param_list >= len(names):
                    link.param_list = None

    @staticmethod
    def _param_name(msg) -> str:
        raw = msg.param_id
        return (raw if isinstance(raw, str) else raw.decode(errors="replace")).rstrip("\x00")

    def _on_param_request_read(self, link, msg) -> None:
        name = self._param_name(msg)
        try:
            if msg.param_index >= 0:
                name = self.params.by_index(msg.param_index).name
            self._param_value(link, name)
        except ParamError as exc:
            self._statustext(str(exc), ML.MAV_SEVERITY_WARNING, link)

    def _on_param_set(self, link, msg) -> None:
        name = self._param_name(msg)
        try:
            p = self.params.get(name)
            self.params.set(name, decode_value(p.type, msg.param_value))
        except ParamError as exc:
            self.counters["param_set_rejected"] += 1
            self._statustext(str(exc), ML.MAV_SEVERITY_WARNING, link)
            if name in self.params.names():
                self._param_value(link, name)           # the unchanged value, as PX4 answers
            return
        self._param_value(link, name)

    # -- missions ------------------------------------------------------------------------------
    def _mission_ack(self, link, result: int, mission_type: int = 0) -> None:
        self._answer(link, ML.MAVLink_mission_ack_message(0, 0, result, mission_type))

    def _on_mission_count(self, link, msg) -> None:
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type != ML.MAV_MISSION_TYPE_MISSION:
            return self._mission_ack(link, ML.MAV_MISSION_ACCEPTED if msg.count == 0 else ML.MAV_MISSION_UNSUPPORTED,
                                     mission_type)
        if msg.count == 0:
            return self._store_mission(link, [])
        if msg.count > 500:
            return self._mission_ack(link, ML.MAV_MISSION_NO_SPACE)
        self._upload = _Upload(link, msg.count)
        self._request_item(self._upload)

    def _request_item(self, up: _Upload) -> None:
        up.last_request = time.monotonic()
        self._answer(up.link, ML.MAVLink_mission_request_int_message(0, 0, up.next_seq, 0))

    def _upload_timeouts(self, now: float) -> None:
        up = self._upload
        if up is None or now - up.last_request < 1.0:
            return
        up.retries += 1
        if up.retries > 5:
            self._upload = None
            self._mission_ack(up.link, ML.MAV_MISSION_OPERATION_CANCELLED)
            self._statustext("mission upload timed out", ML.MAV_SEVERITY_WARNING, up.link)
            return
        self._request_item(up)

    def _on_mission_item_int(self, link, msg) -> None:
        up = self._upload
        if up is None or link is not up.link:
            return self._mission_ack(link, ML.MAV_MISSION_DENIED)
        if msg.seq != up.next_seq:
            return self._request_item(up)
        up.items.append(msg)
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            return self._request_item(up)
        self._upload = None
        self._store_mission(link, up.items)

    _on_mission_item = _on_mission_item_int

    def _store_mission(self, link, items: list) -> None:
        try:
            mission = to_mission(items)
        except MissionError as exc:
            self._statustext(f"mission rejected: {exc}"[:50], ML.MAV_SEVERITY_WARNING, link)
            return self._mission_ack(link, ML.MAV_MISSION_UNSUPPORTED)
        outcome = self.commander.set_mission(mission)
        if not outcome.accepted:
            self._statustext(outcome.reason, ML.MAV_SEVERITY_WARNING, link)
            return self._mission_ack(link, ML.MAV_MISSION_DENIED)
        self._mission_items = list(items)
        self._mission_ack(link, ML.MAV_MISSION_ACCEPTED)

    def _on_mission_request_list(self, link, msg) -> None:
        if getattr(msg, "mission_type", 0) != ML.MAV_MISSION_TYPE_MISSION:
            return self._answer(link, ML.MAVLink_mission_count_message(0, 0, 0, msg.mission_type))
        self._answer(link, ML.MAVLink_mission_count_message(0, 0, len(self._mission_items), 0))

    def _on_mission_request_int(self, link, msg) -> None:
        if not 0 <= msg.seq < len(self._mission_items):
            return self._mission_ack(link, ML.MAV_MISSION_INVALID_SEQUENCE)
        it = self._mission_items[msg.seq]
        if it.get_type() == "MISSION_ITEM":
            x, y = int(round(it.x * 1e7)), int(round(it.y * 1e7))
            frame = {0: 5, 3: 6}.get(it.frame, it.frame)
        else:
            x, y, frame = it.x, it.y, it.frame
        self._answer(link, ML.MAVLink_mission_item_int_message(
            0, 0, msg.seq, frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3,
            it.param4, x, y, it.z, 0))

    _on_mission_request = _on_mission_request_int

    def _on_mission_ack(self, link, msg) -> None:
        self.counters["mission_acks_received"] += 1

    def _on_mission_clear_all(self, link, msg) -> None:
        if getattr(msg, "mission_type", 0) != ML.MAV_MISSION_TYPE_MISSION:
            return self._mission_ack(link, ML.MAV_MISSION_ACCEPTED, msg.mission_type)
        self._store_mission(link, [])

    def _on_mission_set_current(self, link, msg) -> None:
        outcome = self.commander.set_mission_current(msg.seq)
        if not outcome.accepted:
            return self._statustext(outcome.reason, ML.MAV_SEVERITY_WARNING, link)
        self._answer(link, self._mission_current(self.telemetry()))

"""The MAVLink module: UDP links to ground stations, telemetry out, commands and setpoints in.

Runs in its own thread, never in the 500 Hz tick: it reads the loop's latest
:class:`~flightstack.messages.TelemetrySnapshot` (a reference swap) and calls the commander's
thread-safe command methods. Links follow PX4 SITL: the ground-station link sends to UDP 14550,
the API (offboard) link to 14540, and each answers whoever last wrote to it.

Split by protocol as PX4's mavlink module is; this class owns the links, the tlog, each link's
answer budget and the thread, and wires the parts:

* :mod:`.receiver`: socket reading within a budget, parsing, malformed counters, dispatch;
* :mod:`.streams`: telemetry streams and their rates;
* :mod:`.commands`: COMMAND_LONG / COMMAND_INT and their ACKs;
* :mod:`.mission_protocol`, :mod:`.param_protocol`, :mod:`.log_protocol`, :mod:`.offboard`, :mod:`.timesync`, :mod:`.ftp`.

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

import select
import socket
import threading
import time
from collections import Counter
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import Commander
from flightstack.messages import TelemetrySnapshot
from flightstack.runtime.perf import PerfCounters
from flightstack.vehicle.params import VehicleParams

from mavlink_bridge.link import Link, LinkConfig, TokenBucket  # noqa: F401  (LinkConfig: the public import path)
from mavlink_bridge.commands import FORCE_MAGIC, Commands  # noqa: F401  (FORCE_MAGIC: the old import path)
from mavlink_bridge.log_protocol import LogProtocol, LogSource
from mavlink_bridge.ftp import Ftp
from mavlink_bridge.mission_protocol import MissionProtocol
from mavlink_bridge.offboard import Offboard
from mavlink_bridge.param_protocol import PARAM_LIST_BATCH, ParamProtocol  # noqa: F401  (re-exported)
from mavlink_bridge.params import ParamTable
from mavlink_bridge.receiver import BAD_DATA_COUNTERS, RX_BUDGET, RX_DRAIN_MAX, RX_MAX_DATAGRAM, Receiver, parse_datagram  # noqa: F401
from mavlink_bridge.streams import DATA_STREAMS, DEFAULT_RATES, MAX_STREAM_RATE, MESSAGE_IDS, MESSAGE_NAMES, Streams  # noqa: F401
from mavlink_bridge.signing import SetupSigning, Signing
from mavlink_bridge.timesync import Timesync
from mavlink_bridge.tlog import TlogWriter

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
#: Answers per link (acks, parameter values, mission items, STATUSTEXTs about a request, ...):
#: bursts of ANSWER_BURST, ANSWER_RATE per second sustained. A ground station's connect (version,
#: parameter list, mission download) fits in the burst; a flood of requests gets at most this much
#: back, and MAVLink's request protocols retry what was suppressed.
ANSWER_BURST = 100
#: STATUSTEXT.text's length: longer texts are cut.
STATUSTEXT_LEN = 50
ANSWER_RATE = 200.0
#: A link that has been quiet this long [s] is lost (PX4's COM_DL_LOSS_T default). The vehicle
#: carries on (PX4's NAV_DLL_ACT 0: a mission in progress is flown to its end); the loss is
#: counted and announced, and so is the link's return.
LINK_LOSS_S = 10.0


class MavlinkBridge:
    """Args:
        commander: the served vehicle's commander (thread-safe command methods).
        params: the parameter table.
        telemetry: callable returning the latest TelemetrySnapshot (or None before the first tick).
        links: UDP links.
        sysid, compid: our MAVLink address.
        tlog_path: where to write the .tlog (None: no log).
        thrust_max: N, to normalize ACTUATOR_OUTPUT_STATUS to [0, 1].
        force_scale: (3,) N per unit of normalized offboard thrust per body axis (FLU), PX4's
            normalization (``effectiveness.normalized_force_scale``); None: thrust setpoints refused.
        rx_budget: datagrams parsed per link per iteration (the rest are dropped unparsed).
        answer_rate, answer_burst: the token bucket of each link's answers [packets/s, packets].
        vehicle: the vehicle's data, for its battery and gravity (None: no battery reported).
        signing: MAVLink 2 signing (None: packets go out unsigned, signatures in are not checked).
        logs: the flight logger whose files LOG_REQUEST_LIST / LOG_REQUEST_DATA serve (None: no logs).
    """

    def __init__(self, commander: Commander, params: ParamTable, telemetry: Callable[[], TelemetrySnapshot | None],
                 links: list[LinkConfig], sysid: int = 1, compid: int = 1, tlog_path=None,
                 thrust_max: float = 1.0, rx_budget: int = RX_BUDGET, answer_rate: float = ANSWER_RATE,
                 answer_burst: float = ANSWER_BURST, vehicle: VehicleParams | None = None,
                 signing: Signing | None = None, logs: LogSource | None = None, force_scale=None) -> None:
        self.commander = commander
        self.params = params
        self.telemetry = telemetry
        self.sysid, self.compid = sysid, compid
        self.thrust_max = thrust_max
        self.force_scale = None if force_scale is None else np.asarray(force_scale, float)
        self.counters: Counter[str] = Counter()
        self.signing = signing
        self.link_loss_s = LINK_LOSS_S
        # Each bridge iteration's work [s]: wall time, and the thread's CPU time (without the waits for
        # the GIL or for a stopped vCPU: the bridge's own share, tools/rt_budget.py).
        self.perf = PerfCounters(("bridge_work", "bridge_cpu"))
        self.tlog = TlogWriter(tlog_path) if tlog_path else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # The protocols; each gives the receiver its message handlers (and the commands table its
        # commands), so that a message id or a command has one handler and the table says which.
        self.receiver = Receiver(self, rx_budget)
        self.streams = (Streams(self, thrust_max, vehicle.battery, vehicle.gravity) if vehicle is not None
                        else Streams(self, thrust_max))
        self.commands = Commands(self)
        self.missions = MissionProtocol(self)
        self.param_protocol = ParamProtocol(self, params)
        self.log_protocol = LogProtocol(self, logs)
        #: Told of every STATUSTEXT broadcast (news, not answers), as (text, severity): the flight
        #: log records them.
        self.statustext_listeners: list[Callable[[str, int], None]] = []
        for part in (self.streams, self.commands, self.missions, self.param_protocol, self.log_protocol,
                     Offboard(self), Timesync(self), Ftp(self), SetupSigning(self)):
            self.receiver.add(part.message_handlers())
        self.commands.add(self.streams.command_handlers())
        self.links: list[Link] = []
        for cfg in links:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RX_SOCKET_BUFFER)
            sock.bind((cfg.bind_host, cfg.local_port))
            sock.setblocking(False)
            mav = ML.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            mav.robust_parsing = True
            link = Link(cfg, sock, mav, (cfg.remote_host, cfg.remote_port), TokenBucket(answer_rate, answer_burst),
                         link_id=len(self.links))
            if signing is not None:
                # pymavlink's parser would check signatures itself once its packer has a key (and
                # would let a forged timestamp lock a stream out): a parser of its own, no key.
                signing.configure(mav, link.link_id)
                link.parser = ML.MAVLink(None, srcSystem=sysid, srcComponent=compid)
                link.parser.robust_parsing = True
            self.links.append(link)

    @property
    def rates(self) -> dict[str, float]:
        """The telemetry rates [Hz] per message name."""
        return self.streams.rates

    @property
    def rx_budget(self) -> int:
        return self.receiver.rx_budget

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
            cpu_start = time.thread_time()
            saturated = False
            for sock in readable:
                saturated |= self._receive(next(link for link in self.links if link.sock is sock))
            now = time.monotonic()
            try:
                self.streams.send_due(now)
                self._continue_param_lists()
                self._forward_commander_news()
                self.missions.upload_timeouts(now)
                self._check_link_loss(now)
                self.log_protocol.send_due()
            except Exception as exc:  # noqa: BLE001: the bridge must outlive any one bad message
                self.counters["bridge_errors"] += 1
                self.statustext(f"bridge error: {type(exc).__name__}", ML.MAV_SEVERITY_ERROR)
            if self.tlog is not None and now - last_flush > 1.0:
                self.tlog.flush()
                last_flush = now
            work = time.perf_counter() - work_start
            self.perf.record(0, work)
            self.perf.record(1, time.thread_time() - cpu_start)
            if saturated:
                self._stop.wait(max(RX_FLOOD_PAUSE, work * (1.0 / RX_FLOOD_DUTY - 1.0)))

    # The steps of an iteration, callable one at a time by tests on an unstarted bridge.
    def _receive(self, link: Link) -> bool:
        return self.receiver.receive(link)

    def _check_link_loss(self, now: float) -> None:
        for link in self.links:
            quiet = link.last_rx > 0 and now - link.last_rx > self.link_loss_s
            if quiet != link.lost:
                link.lost = quiet
                self.counters["link_lost" if quiet else "link_regained"] += 1
                self.statustext(f"{link.config.name} link {'lost' if quiet else 'regained'}",
                                ML.MAV_SEVERITY_WARNING if quiet else ML.MAV_SEVERITY_INFO)

    def _continue_param_lists(self) -> None:
        self.param_protocol.continue_lists(self.links)

    def _forward_commander_news(self) -> None:
        events, messages = self.commander.drain()
        for text in messages:
            self.statustext(text)
        self.missions.forward_progress(events)

    # -- sending (the parts send through these) -------------------------------------------------
    def log(self, buf: bytes) -> None:
        """Write a packet, sent or received, to the tlog (if any)."""
        if self.tlog is not None:
            self.tlog.write(buf)

    def send(self, link: Link, msg) -> None:
        try:
            if self.signing is not None:
                self.signing.stamp(link.mav)
            buf = msg.pack(link.mav)
            link.sock.sendto(buf, link.remote)
        except OSError:
            self.counters["tx_errors"] += 1
            return
        self.counters["tx_packets"] += 1
        self.log(buf)

    def broadcast(self, msg) -> None:
        for link in self.links:
            self.send(link, msg)

    def answer(self, link: Link, msg) -> None:
        """Send an answer to a request, if the link's answer budget allows (telemetry is not one)."""
        if not link.answers.take():
            self.counters["tx_answers_suppressed"] += 1
            return
        self.counters["tx_answers"] += 1
        self.send(link, msg)

    def statustext(self, text: str, severity: int = ML.MAV_SEVERITY_INFO, link: Link | None = None) -> None:
        """To every link (news of the vehicle), or to one as an answer (about its request)."""
        msg = ML.MAVLink_statustext_message(severity, text[:STATUSTEXT_LEN].encode())
        if link is None:
            for listener in self.statustext_listeners:
                listener(text, severity)
            self.broadcast(msg)
        else:
            self.answer(link, msg)

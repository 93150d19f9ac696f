"""The MAVLink bridge in a process of its own, as PX4's mavlink module is a task of its own.

In a thread, the bridge shares the flight-stack process's GIL with the 500 Hz loop: parsing a
flood, encoding streams and answering requests are all Python, and the loop waits for the GIL
behind them (measured: tick overruns during a flood, tick p99 2-3x the lockstep baseline with a
client). In a process, the bridge's Python runs beside the loop, not between its ticks. What
crosses the process boundary is small and bounded:

* flight-stack process -> bridge: the latest :class:`~flightstack.messages.TelemetrySnapshot`
  (pickled at most every ``FEED_PERIOD_S``, by a feed thread, never by the loop thread) and the
  commander's news (events and messages for STATUSTEXT and mission progress);
* bridge -> flight-stack process: calls of the commander's and the parameter table's methods (arm,
  set_mode, offboard_setpoint, set_mission, params.set, ...) as remote calls, answered by one
  service thread, so every check and every parameter's ``apply`` still runs where the flight stack
  lives; and, every ``REPORT_PERIOD_S``, the bridge's counters and perf summary.

The bridge itself (:class:`~.bridge.MavlinkBridge`, with all its protocols) is unchanged: it is
built in the child with proxies for the commander and the parameter table. Its receive budget
still bounds how many datagrams become remote calls per iteration.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable

from flightstack.messages import TelemetrySnapshot

from mavlink_bridge.params import Param, ParamTable

#: How often the feed thread sends a new snapshot and the commander's news [s]: twice the
#: snapshot rate (100 Hz), so a stream at 50 Hz never sends a snapshot older than 10 ms.
FEED_PERIOD_S = 0.005
#: How often the bridge process reports its counters and perf summary [s].
REPORT_PERIOD_S = 0.5
#: How long a remote call may take before the bridge gives up on it [s] (the flight-stack
#: process answers in microseconds; this only bounds a stop or a wedged process).
CALL_TIMEOUT_S = 2.0
#: How long to wait for the bridge process to open its sockets, and to exit [s].
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0


class RemoteCallError(RuntimeError):
    """A remote call could not be made (the other process is gone or did not answer in time)."""


@dataclass(frozen=True)
class _Call:
    target: str                       # "commander" | "params" | "logs"
    name: str                         # method or attribute
    args: tuple = ()
    kwargs: dict | None = None
    attribute: bool = False           # read an attribute instead of calling a method
    seq: int = 0                      # echoed in the answer: a late answer is never taken for the next call's


@dataclass(frozen=True)
class _Statustext:
    """A STATUSTEXT the bridge broadcast (news): the flight-stack process's listeners (the flight
    log) are told of it."""

    text: str
    severity: int


@dataclass(frozen=True)
class _Report:
    counters: dict
    perf: dict                        # counter name -> PerfCounters.summary()


def _transferable(value: Any) -> Any:
    """What a remote call answers: a parameter without its ``apply`` (a closure over the flight
    stack, which stays in its process)."""
    if isinstance(value, Param):
        return dataclasses.replace(value, apply=None)
    return value


def _method_names(obj: object) -> frozenset[str]:
    """The public methods of an object's class (properties and data are read as attributes)."""
    cls = type(obj)
    return frozenset(name for name in dir(cls) if not name.startswith("_") and callable(getattr(cls, name, None)))


# ------------------------------------------------------------------------------------------------
# The bridge process's side
# ------------------------------------------------------------------------------------------------
class _CallClient:
    """Makes remote calls over one connection (one call at a time; reports share the connection)."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._lock = threading.Lock()
        self._seq = 0

    def call(self, call: _Call) -> Any:
        with self._lock:
            self._seq += 1
            call = dataclasses.replace(call, seq=self._seq)
            deadline = time.monotonic() + CALL_TIMEOUT_S
            try:
                self._conn.send(call)
                while True:
                    if not self._conn.poll(max(0.0, deadline - time.monotonic())):
                        raise RemoteCallError(f"{call.target}.{call.name}: no answer in {CALL_TIMEOUT_S} s")
                    seq, ok, value = self._conn.recv()
                    if seq == call.seq:
                        break                 # older answers belong to calls that timed out
            except (EOFError, OSError, BrokenPipeError) as exc:
                raise RemoteCallError(f"{call.target}.{call.name}: flight-stack process gone ({exc})") from None
        if not ok:
            raise value
        return value

    def report(self, report: _Report) -> None:
        with self._lock:
            try:
                self._conn.send(report)
            except (OSError, BrokenPipeError):
                pass


class _Remote:
    """Stands in the bridge process for an object of the flight-stack process: methods become
    remote calls, anything else a remote attribute read."""

    def __init__(self, client: _CallClient, target: str, methods: frozenset[str]) -> None:
        self._client, self._target, self._methods = client, target, methods

    def _invoke(self, name: str, *args, **kwargs) -> Any:
        return self._client.call(_Call(self._target, name, args, kwargs or None))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._methods:
            return functools.partial(self._invoke, name)
        return self._client.call(_Call(self._target, name, attribute=True))

    def __len__(self) -> int:
        return self._invoke("__len__")


class _RemoteCommander(_Remote):
    """The commander's proxy: its news arrive with the feed, so ``drain`` is local."""

    def __init__(self, client: _CallClient, methods: frozenset[str]) -> None:
        super().__init__(client, "commander", methods)
        self._news_lock = threading.Lock()
        self._events: list = []
        self._messages: list = []

    def add_news(self, events: list, messages: list) -> None:
        with self._news_lock:
            self._events.extend(events)
            self._messages.extend(messages)

    def drain(self) -> tuple[list, list]:
        with self._news_lock:
            events, messages = self._events, self._messages
            self._events, self._messages = [], []
        return events, messages


class _RemoteLogs(_Remote):
    """The flight logger's proxy for log download: the directory is fixed, the file in progress is
    asked for, and the logger's news (e.g. "Logging stopped") arrive with the feed."""

    def __init__(self, client: _CallClient, methods: frozenset[str], log_dir: Path | None) -> None:
        super().__init__(client, "logs", methods)
        self.log_dir = log_dir
        self.news: collections.deque = collections.deque(maxlen=100)


def _set_remotely(params: _Remote, name: str, value: float) -> None:
    params.set(name, value)        # raises the flight-stack process's ParamError when refused


def _param_mirror(params: _Remote, param_list: list[Param]) -> ParamTable:
    """The bridge's parameter table in the bridge process: reads are local; a set is validated here,
    then set (validated again and applied) in the flight-stack process, and kept only if that
    succeeded. Values changed there by other means arrive with the feed."""
    mirror = ParamTable()
    for p in param_list:
        mirror.add(dataclasses.replace(p, apply=functools.partial(_set_remotely, params, p.name)))
    return mirror


def _bridge_process_main(calls: Connection, feed: Connection) -> None:
    """Entry point of the bridge process: the first message on ``feed`` says what to build."""
    from flightstack.runtime.threads import pin_thread

    from mavlink_bridge.bridge import MavlinkBridge

    commander_methods, params_methods, param_list, logs_spec, bridge_args = feed.recv()
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the flight-stack process decides when to stop
    pin_thread("planner")                             # off the loop's core
    client = _CallClient(calls)
    commander = _RemoteCommander(client, commander_methods)
    params = _param_mirror(_Remote(client, "params", params_methods), param_list)
    logs = None if logs_spec is None else _RemoteLogs(client, *logs_spec)
    latest: list[TelemetrySnapshot | None] = [None]
    try:
        bridge = MavlinkBridge(commander, params, lambda: latest[0], logs=logs, **bridge_args)
    except OSError as exc:
        feed.send(("failed", exc.errno, exc.strerror or str(exc)))
        return
    bridge.statustext_listeners.append(lambda text, severity: client.report(_Statustext(text, severity)))
    feed.send(("ready", None, None))

    def report() -> None:
        client.report(_Report(dict(bridge.counters), {name: bridge.perf.summary(name) for name in bridge.perf.names}))

    next_report = time.monotonic()
    started = False
    while True:
        if feed.poll(REPORT_PERIOD_S / 2):
            try:
                kind, *payload = feed.recv()
            except (EOFError, OSError):
                break
            if kind == "snapshot":
                latest[0] = pickle.loads(payload[0])
            elif kind == "news":
                commander.add_news(*payload)
            elif kind == "log_news" and logs is not None:
                logs.news.extend(payload[0])
            elif kind == "params":
                for name, value in payload[0].items():
                    params.get(name).value = value
            elif kind == "start" and not started:
                bridge.start()
                started = True
            elif kind == "stop":
                break
        if time.monotonic() >= next_report:
            report()
            next_report = time.monotonic() + REPORT_PERIOD_S
    bridge.stop()
    report()
    client.report(None)                                # end of reports: the service thread may exit


# ------------------------------------------------------------------------------------------------
# The flight-stack process's side
# ------------------------------------------------------------------------------------------------
class _RemotePerf:
    """``bridge.perf`` for readers in the flight-stack process: the bridge process's last report."""

    def __init__(self) -> None:
        self.reported: dict[str, dict] = {}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.reported)

    def summary(self, name: str) -> dict:
        return self.reported.get(name, {"count": 0})


class BridgeProcess:
    """:class:`~.bridge.MavlinkBridge`'s interface (start, stop, counters, perf), with the bridge in a
    process of its own. Same arguments as MavlinkBridge; raises OSError when the bridge process
    cannot open its sockets (as MavlinkBridge does), after the process has ended.
    """

    def __init__(self, commander: Any, params: Any, telemetry: Callable[[], TelemetrySnapshot | None],
                 links: list, logs: Any = None, **bridge_args: Any) -> None:
        self.commander, self.params, self.telemetry, self.logs = commander, params, telemetry, logs
        #: Told of every STATUSTEXT the bridge broadcasts, as (text, severity), as MavlinkBridge's.
        self.statustext_listeners: list[Callable[[str, int], None]] = []
        self.counters: Counter[str] = Counter()
        self.perf = _RemotePerf()
        self.remote_calls = Counter()                   # name -> calls served
        self.remote_errors = 0                          # calls that raised (sent back to the bridge)
        self._targets = {"commander": commander, "params": params, "logs": logs}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # A fresh interpreter (not fork: that would copy the loop's threads' locks; not
        # multiprocessing's spawn: that re-runs the user's __main__ script) on two socket pairs.
        calls_parent, calls_child = socket.socketpair()
        feed_parent, feed_child = socket.socketpair()
        package_root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")]))
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mavlink_bridge.process", str(calls_child.fileno()), str(feed_child.fileno())],
            pass_fds=(calls_child.fileno(), feed_child.fileno()), env=env, stdin=subprocess.DEVNULL)
        calls_child.close()
        feed_child.close()
        self._calls = Connection(calls_parent.detach())
        self._feed = Connection(feed_parent.detach())
        logs_spec = None if logs is None else (_method_names(logs), logs.log_dir)
        self._feed.send((_method_names(commander), _method_names(params), self._param_list(), logs_spec,
                         dict(bridge_args, links=links)))
        if not self._feed.poll(START_TIMEOUT_S):
            self.process.kill()
            raise OSError(0, "the bridge process did not start")
        try:
            kind, errno, text = self._feed.recv()
        except EOFError:
            kind, errno, text = "failed", 0, f"the bridge process ended (exit code {self.process.wait()})"
        if kind != "ready":
            self.process.wait(STOP_TIMEOUT_S)
            raise OSError(errno, text)

    def _param_list(self) -> list[Param]:
        return [_transferable(self.params.get(name)) for name in self.params.names()]

    def _param_values(self) -> dict[str, float]:
        return {name: self.params.get(name).value for name in self.params.names()}

    @property
    def pid(self) -> int:
        return self.process.pid

    def start(self) -> None:
        for target, name in ((self._serve_calls, "bridge-calls"), (self._feed_bridge, "bridge-feed")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        self._feed.send(("start",))

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            self._feed.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        try:
            self.process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(STOP_TIMEOUT_S)
        for thread in self._threads:
            thread.join(STOP_TIMEOUT_S)

    # -- threads ---------------------------------------------------------------------------------
    def _serve_calls(self) -> None:
        """Answer the bridge's remote calls, and take its reports, until it ends."""
        while True:
            try:
                message = self._calls.recv()
            except (EOFError, OSError):
                return
            if message is None:
                return
            if isinstance(message, _Statustext):
                for listener in self.statustext_listeners:
                    listener(message.text, message.severity)
                continue
            if isinstance(message, _Report):
                self.counters = Counter(message.counters)
                self.perf.reported = message.perf
                continue
            self.remote_calls[message.name] += 1
            try:
                obj = self._targets[message.target]
                value = getattr(obj, message.name)
                if not message.attribute:
                    value = value(*message.args, **(message.kwargs or {}))
                answer = (message.seq, True, _transferable(value))
            except Exception as exc:  # noqa: BLE001: the bridge gets the error, as a local call would
                self.remote_errors += 1
                answer = (message.seq, False, exc)
            try:
                self._calls.send(answer)
            except (OSError, BrokenPipeError):
                return
            except (pickle.PicklingError, TypeError, AttributeError) as exc:
                self._calls.send((message.seq, False, RemoteCallError(f"{message.name}: answer not transferable: {exc}")))

    def _feed_bridge(self) -> None:
        """Send the latest snapshot (when it changed) and the commander's news."""
        last = None
        values, next_values = self._param_values(), time.monotonic()
        while not self._stop.wait(FEED_PERIOD_S):
            try:
                if time.monotonic() >= next_values:
                    now_values = self._param_values()
                    changed = {k: v for k, v in now_values.items() if values.get(k) != v}
                    if changed:
                        self._feed.send(("params", changed))
                    values, next_values = now_values, time.monotonic() + REPORT_PERIOD_S
                snapshot = self.telemetry()
                if snapshot is not None and snapshot is not last:
                    self._feed.send(("snapshot", pickle.dumps(snapshot, pickle.HIGHEST_PROTOCOL)))
                    last = snapshot
                events, messages = self.commander.drain()
                if events or messages:
                    self._feed.send(("news", events, messages))
                log_news = getattr(self.logs, "news", None)
                if log_news:
                    items = [log_news.popleft() for _ in range(len(log_news))]
                    self._feed.send(("log_news", items))
            except (OSError, BrokenPipeError):
                return


def _child_entry(argv: list[str]) -> None:
    calls_fd, feed_fd = (int(a) for a in argv)
    _bridge_process_main(Connection(calls_fd), Connection(feed_fd))


if __name__ == "__main__":
    # Run as ``python -m mavlink_bridge.process``: the classes that cross the pipes must be the
    # importable module's (mavlink_bridge.process._Report), not this __main__ copy's.
    from mavlink_bridge import process as _module

    _module._child_entry(sys.argv[1:])

"""The 3D view of a flight with Rerun (``rerun-sdk``, the ``viz`` extra; docs/viz.md).

Three ways in, one set of entities and one default layout:

* ``sitl run ... --viz`` writes ``DIR/recording.rrd`` from the run's log after the run
  (:func:`track_from_run`, :func:`write_recording`): the loop is not touched;
* ``sitl serve --viz`` streams live (:class:`LiveView`): a thread of its own reads, at a modest rate,
  the telemetry snapshot the MAVLink bridge already reads (``SitlServer.telemetry()``) and the
  planner's latest prediction (``CiLQRPlanner.prediction``), so the 500 Hz loop pays nothing for it;
  a web viewer is served over HTTP, no display needed;
* ``sitl replay FILE.ulg`` converts a ULog (sitl/replay.py builds a :class:`FlightTrack` from it).

Entities (world ENU, z up; body FLU), on the timeline ``sim_time``:

=============================  =====================================================================
``world/vehicle``              the body's pose (Transform3D: translation, rotation matrix)
``world/vehicle/body``         hub and arms (static, body frame)
``world/vehicle/rotors``       eight discs on their thrust axes (static, body frame)
``world/vehicle/thrust``       one arrow per rotor along its axis, length u / u_max, coloured by the
                               thrust's distance to the nearer bound (red on a bound, green midway)
``world/reference``            the reference pose (Transform3D with axes)
``world/trail``                the last TRAIL_S seconds of flown positions
``world/prediction``           CiLQR's predicted positions over its horizon (each plan at its first tick)
``plots/position_error``       |p_r - p| [m]
``plots/u_act``                u_act per motor [N] (a replayed ULog: the commands, ``u_cmd``, see replay)
``plots/allocation_source``    0 MBNO, 1 plan, 2 idle (flightstack.messages.AllocationSource)
``plots/solve_time_ms``        the planner's solve time per plan [ms]
=============================  =====================================================================

Rerun's usage analytics: the SDK calls made here (saving a file, the gRPC and web-viewer servers)
send none; the native viewer (``rerun FILE.rrd``) does by default, so :func:`analytics_off_unless_chosen`
writes Rerun's own "disabled" setting when the user has none yet (``rerun analytics enable`` turns
them on; so does OMNIOCTA_RERUN_ANALYTICS=1 before our first call).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from flightstack.vehicle.params import VehicleParams

if TYPE_CHECKING:                                          # rerun is optional (the viz extra)
    import rerun as rr

    from flightstack.planning.planner import Prediction

#: The Rerun SDK this module is written against (pyproject.toml's viz extra pins it).
RERUN_VERSION = "0.41.0"
TIMELINE = "sim_time"
APPLICATION_ID = "omniocta_sitl"

VEHICLE = "world/vehicle"
BODY = "world/vehicle/body"
ROTORS = "world/vehicle/rotors"
THRUST = "world/vehicle/thrust"
REFERENCE = "world/reference"
TRAIL = "world/trail"
PREDICTION = "world/prediction"
GROUND = "world/ground"
POSITION_ERROR = "plots/position_error"
U_ACT = "plots/u_act"
ALLOCATION_SOURCE = "plots/allocation_source"
SOLVE_TIME = "plots/solve_time_ms"

TRAIL_S = 3.0                 # s of trail behind the vehicle
ARROW_LENGTH_M = 1.0          # m, the arrow of a motor at u_max
GROUND_HALF_M = 2.5           # m, half the side of the ground grid (0.5 m squares)
DEFAULT_RATE_HZ = 50.0        # 3D frames per simulated second of a recording
LIVE_RATE_HZ = 25.0           # how often the live view reads the snapshot (wall clock)
GRPC_PORT = 9876              # Rerun's default ports
WEB_PORT = 9090
ANALYTICS_OPT_IN_ENV = "OMNIOCTA_RERUN_ANALYTICS"

# Thrust colours by distance to the nearer bound, as a fraction of half the range (0: on a bound).
_COLOUR_STOPS = np.array([0.0, 0.15, 1.0])
_COLOURS = np.array([[230, 40, 40], [250, 200, 40], [60, 200, 90]], float)


class VizUnavailable(RuntimeError):
    """The 3D view needs the viz extra (rerun-sdk) or could not start; the message says which."""


def import_rerun():
    """The rerun module, or VizUnavailable saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise VizUnavailable("the 3D view needs Rerun: pip install -e '.[viz]' "
                             f"(rerun-sdk=={RERUN_VERSION})") from None
    if rerun.__version__ != RERUN_VERSION:
        print(f"warning: rerun-sdk {rerun.__version__} installed, this view is written for {RERUN_VERSION}",
              file=sys.stderr)
    return rerun


def _rerun_config_dir() -> Path:
    """Where Rerun keeps analytics.json (its `directories` crate's config dir on Linux)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rerun"


def analytics_off_unless_chosen() -> Path | None:
    """Write Rerun's analytics setting as disabled if the user has none yet (no analytics.json:
    they never ran a Rerun viewer). The file written is the one ``rerun analytics disable`` writes,
    so ``rerun analytics enable`` undoes it. Returns the file written, or None if left alone."""
    if os.environ.get(ANALYTICS_OPT_IN_ENV) == "1":
        return None
    config_dir = _rerun_config_dir()
    config = config_dir / "analytics.json"
    if config.exists():
        return None
    data_home = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    try:
        config_dir.mkdir(parents=True, exist_ok=True)
        config.write_text(json.dumps({
            "analytics_enabled": False, "analytics_id": uuid.uuid4().hex, "metadata": {},
            "config_file_path": str(config), "data_dir_path": str(Path(data_home) / "rerun" / "analytics")}))
    except OSError:
        return None                       # an unwritable home: nothing to protect either
    return config


# -- the vehicle as drawn -------------------------------------------------------------------------

@dataclass(frozen=True)
class VehicleGeometry:
    """Rotor positions and axes in the body frame, from the vehicle file's allocation columns
    [u_i; r_i x u_i + kappa_i u_i]: the rotor is drawn on its thrust line at the point nearest the
    centre of mass, u_i x m_i (the file's position when it is perpendicular to the axis)."""

    rotor_positions: np.ndarray   # (n, 3) m, body
    rotor_axes: np.ndarray        # (n, 3) unit, body
    thrust_min: np.ndarray        # (n,) N
    thrust_max: np.ndarray        # (n,) N
    rotor_radius: float           # m

    @classmethod
    def of(cls, vehicle: VehicleParams) -> VehicleGeometry:
        A = np.asarray(vehicle.allocation_matrix, float)
        axes = (A[:3] / np.linalg.norm(A[:3], axis=0)).T
        positions = np.cross(axes, A[3:].T)
        radius = 0.5 * vehicle.battery.rotor_diameter if vehicle.battery is not None else 0.1
        return cls(positions, axes, np.asarray(vehicle.thrust_min, float), np.asarray(vehicle.thrust_max, float),
                   radius)

    @property
    def rotor_count(self) -> int:
        return len(self.rotor_axes)

    def thrust_vectors(self, thrust: np.ndarray) -> np.ndarray:
        """(..., n) N -> (..., n, 3) m: each rotor's arrow, ARROW_LENGTH_M at u_max."""
        scale = np.asarray(thrust, float) / self.thrust_max * ARROW_LENGTH_M
        return scale[..., None] * self.rotor_axes

    def thrust_colours(self, thrust: np.ndarray) -> np.ndarray:
        """(..., n) N -> (..., n, 3) uint8: red on a bound, yellow near one, green midway."""
        span = np.maximum(self.thrust_max - self.thrust_min, 1e-9)
        fraction = (np.asarray(thrust, float) - self.thrust_min) / span
        distance = np.clip(2.0 * np.minimum(fraction, 1.0 - fraction), 0.0, 1.0)
        rgb = [np.interp(distance, _COLOUR_STOPS, _COLOURS[:, c]) for c in range(3)]
        return np.stack(rgb, axis=-1).astype(np.uint8)


def _quaternion_z_to(axis: np.ndarray) -> np.ndarray:
    """xyzw of the shortest rotation taking +z to a unit axis."""
    z = np.array([0.0, 0.0, 1.0])
    half = z + axis
    if np.linalg.norm(half) < 1e-9:                   # opposite: half a turn about x
        return np.array([1.0, 0.0, 0.0, 0.0])
    half /= np.linalg.norm(half)
    return np.array([*np.cross(z, half), float(z @ half)])


# -- what a recording holds -----------------------------------------------------------------------

@dataclass
class Series:
    """Samples of one quantity: times [s] and values (first axis = time)."""

    t: np.ndarray
    values: np.ndarray


@dataclass
class FlightTrack:
    """A flight as the view draws it, each quantity on its own times (a ULog's topics differ)."""

    position: Series                        # (m, 3) m, world ENU
    attitude: Series                        # (m, 3, 3) body FLU -> world ENU
    thrust: Series | None = None            # (m, n) N: u_act (a run), the commands (a replayed ULog)
    ref_position: Series | None = None      # (m, 3)
    ref_attitude: Series | None = None      # (m, 3, 3)
    position_error: Series | None = None    # (m,) m
    allocation_source: Series | None = None  # (m,)
    solve_time_ms: Series | None = None     # (m,) ms
    predictions: list = field(default_factory=list)   # flightstack.planning.planner.Prediction, with dt
    dt: float = 0.002                       # s per tick (a prediction's start_tick -> time)
    name: str = "flight"


def track_from_run(log: dict[str, np.ndarray], predictions: list[Prediction] | None = None, dt: float = 0.002,
                   rate_hz: float = DEFAULT_RATE_HZ, name: str = "run") -> FlightTrack:
    """A run's log.npz arrays (sitl/log.py) at ``rate_hz`` (every tick up to the loop's rate)."""
    t = np.asarray(log["t"], float)
    every = max(1, int(round(1.0 / (rate_hz * dt))))
    rows = np.arange(0, len(t), every)
    ts = t[rows]

    def series(key):
        return Series(ts, np.asarray(log[key])[rows])

    error = np.linalg.norm(log["ref_position"] - log["position"], axis=1)
    predictions = list(predictions or ())
    solve = None
    if predictions:
        solve = Series(np.array([p.start_tick * dt for p in predictions]),
                       np.array([p.solve_time_s * 1e3 for p in predictions]))
    return FlightTrack(series("position"), series("attitude"), series("u_act"), series("ref_position"),
                       series("ref_attitude"), Series(ts, error[rows]),
                       Series(ts, np.asarray(log["alloc_source"])[rows].astype(float)), solve, predictions, dt,
                       name)


# -- writing ----------------------------------------------------------------------------------------

def blueprint():
    """The default layout: the 3D view beside the four time series."""
    import rerun.blueprint as rrb
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="vehicle", origin="world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="position error [m]", origin=POSITION_ERROR),
                rrb.TimeSeriesView(name="u_act per motor [N]", origin=U_ACT),
                rrb.TimeSeriesView(name="allocation source (0 MBNO, 1 plan, 2 idle)", origin=ALLOCATION_SOURCE),
                rrb.TimeSeriesView(name="planner solve time [ms]", origin=SOLVE_TIME),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="expanded"),
    )


def log_static(rec: rr.RecordingStream, geometry: VehicleGeometry, thrust_label: str = "u_act") -> None:
    """The frame convention, the ground grid, the vehicle's hub, arms and rotors, and series names."""
    import rerun as rr
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    ticks = np.arange(-GROUND_HALF_M, GROUND_HALF_M + 0.01, 0.5)
    grid = [[[x, -GROUND_HALF_M, 0.0], [x, GROUND_HALF_M, 0.0]] for x in ticks] + \
        [[[-GROUND_HALF_M, y, 0.0], [GROUND_HALF_M, y, 0.0]] for y in ticks]
    rec.log(GROUND, rr.LineStrips3D(grid, radii=0.004, colors=[[120, 120, 120]]), static=True)
    arms = [[[0.0, 0.0, 0.0], list(p)] for p in geometry.rotor_positions]
    rec.log(BODY, rr.LineStrips3D(arms, radii=0.012, colors=[[70, 70, 80]]), rr.Boxes3D(half_sizes=[[0.07, 0.07, 0.04]],
            colors=[[50, 50, 60]], fill_mode="solid"), static=True)
    n = geometry.rotor_count
    rec.log(ROTORS, rr.Cylinders3D(lengths=np.full(n, 0.01), radii=np.full(n, geometry.rotor_radius),
                                   centers=geometry.rotor_positions,
                                   quaternions=[rr.Quaternion(xyzw=_quaternion_z_to(a)) for a in geometry.rotor_axes],
                                   colors=[[70, 110, 230, 170]], fill_mode="solid",
                                   labels=[f"{i + 1}" for i in range(n)]), static=True)
    rec.log(THRUST, rr.Arrows3D.from_fields(origins=geometry.rotor_positions, radii=0.02), static=True)
    rec.log(REFERENCE, rr.TransformAxes3D(0.3), static=True)
    rec.log(U_ACT, rr.SeriesLines(names=[f"{thrust_label} {i + 1}" for i in range(n)]), static=True)
    rec.log(ALLOCATION_SOURCE, rr.SeriesPoints(markers="circle", marker_sizes=2.0), static=True)
    rec.log(SOLVE_TIME, rr.SeriesPoints(markers="circle", marker_sizes=2.0), static=True)


def _trail_strips(t: np.ndarray, positions: np.ndarray, at: np.ndarray) -> list[np.ndarray]:
    """For each time in ``at``, the positions of the last TRAIL_S seconds up to it."""
    end = np.searchsorted(t, at, side="right")
    start = np.searchsorted(t, at - TRAIL_S, side="left")
    return [positions[a:b] for a, b in zip(start, end)]


def _send_series(rec: rr.RecordingStream, entity: str, series: Series | None) -> None:
    import rerun as rr
    if series is not None and len(series.t):
        rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=series.t)],
                         columns=rr.Scalars.columns(scalars=np.asarray(series.values, float)))


def send_track(rec: rr.RecordingStream, track: FlightTrack, geometry: VehicleGeometry,
               trail_before: Series | None = None) -> None:
    """Every entity of a track, in columns (one call per entity and component). ``trail_before``:
    positions flown before the track (a live view's earlier batches), for the trail's start."""
    import rerun as rr

    def index(t):
        return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))]

    rec.send_columns(VEHICLE, indexes=index(track.position.t),
                     columns=rr.Transform3D.columns(translation=track.position.values))
    rec.send_columns(VEHICLE, indexes=index(track.attitude.t),
                     columns=rr.Transform3D.columns(mat3x3=track.attitude.values))
    if track.thrust is not None and len(track.thrust.t):
        u = np.asarray(track.thrust.values, float)
        n = geometry.rotor_count
        rec.send_columns(THRUST, indexes=index(track.thrust.t), columns=rr.Arrows3D.columns(
            vectors=geometry.thrust_vectors(u).reshape(-1, 3),
            colors=geometry.thrust_colours(u).reshape(-1, 3)).partition([n] * len(u)))
        _send_series(rec, U_ACT, track.thrust)
    if track.ref_position is not None:
        rec.send_columns(REFERENCE, indexes=index(track.ref_position.t),
                         columns=rr.Transform3D.columns(translation=track.ref_position.values))
    if track.ref_attitude is not None:
        rec.send_columns(REFERENCE, indexes=index(track.ref_attitude.t),
                         columns=rr.Transform3D.columns(mat3x3=track.ref_attitude.values))
    flown_t, flown = track.position.t, np.asarray(track.position.values, float)
    if trail_before is not None and len(trail_before.t):
        flown_t, flown = np.concatenate([trail_before.t, flown_t]), np.concatenate([trail_before.values, flown])
    strips = _trail_strips(flown_t, flown, track.position.t)
    rec.send_columns(TRAIL, indexes=index(track.position.t), columns=[
        *rr.LineStrips3D.columns(strips=[s if len(s) > 1 else np.repeat(s, 2, axis=0) for s in strips]),
        *rr.LineStrips3D.columns(colors=np.tile([[240, 140, 30]], (len(strips), 1)),
                                 radii=np.full(len(strips), 0.008))])
    if track.predictions:
        times = np.array([p.start_tick * track.dt for p in track.predictions])
        rec.send_columns(PREDICTION, indexes=index(times), columns=[
            *rr.LineStrips3D.columns(strips=[p.positions for p in track.predictions]),
            *rr.LineStrips3D.columns(colors=np.tile([[170, 80, 220]], (len(times), 1)),
                                     radii=np.full(len(times), 0.006))])
    _send_series(rec, POSITION_ERROR, track.position_error)
    _send_series(rec, ALLOCATION_SOURCE, track.allocation_source)
    _send_series(rec, SOLVE_TIME, track.solve_time_ms)


def write_recording(track: FlightTrack, geometry: VehicleGeometry, path: str | Path,
                    thrust_label: str = "u_act") -> Path:
    """Write ``path`` (.rrd) with the default blueprint; open it with ``rerun FILE`` or the web viewer."""
    rr = import_rerun()
    analytics_off_unless_chosen()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=track.name)
    rec.save(path, default_blueprint=blueprint())
    log_static(rec, geometry, thrust_label)
    send_track(rec, track, geometry)
    rec.flush()
    rec.disconnect()
    return path


# -- live ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LiveEndpoints:
    grpc_url: str                  # rerun+http://HOST:PORT/proxy (the native viewer: rerun URL)
    web_url: str                   # the web viewer, connected to it


class LiveView:
    """Streams a served vehicle to Rerun from a thread of its own.

    Reads ``telemetry()`` (the snapshot the bridge reads, published by the loop every few ticks)
    and ``prediction()`` at ``rate_hz`` of wall time, and sends them every ``batch`` frames in
    columns (:func:`send_track`, as a recording is written: a tenth of the CPU of one call per
    entity and frame). The loop thread does nothing for it. ``start`` serves gRPC and the web viewer
    and returns their URLs at once (no display needed).
    """

    def __init__(self, vehicle: VehicleParams, telemetry: Callable[[], object],
                 prediction: Callable[[], Prediction | None] = lambda: None, rate_hz: float = LIVE_RATE_HZ,
                 host: str = "127.0.0.1", grpc_port: int = GRPC_PORT, web_port: int = WEB_PORT,
                 web_viewer: bool = True, batch: int = 10, save_to: str | Path | None = None) -> None:
        self.rr = import_rerun()
        self.geometry = VehicleGeometry.of(vehicle)
        self.dt = vehicle.dt
        self.telemetry, self.prediction = telemetry, prediction
        self.period = 1.0 / rate_hz
        self.batch = batch
        self.host, self.grpc_port, self.web_port, self.web_viewer = host, grpc_port, web_port, web_viewer
        self.save_to = None if save_to is None else Path(save_to)
        self.frames = 0                            # snapshots sent (tests, the closing line)
        self._snapshots: list = []
        self._predictions: list = []
        self._trail = Series(np.zeros(0), np.zeros((0, 3)))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_tick = -1
        self._last_window = -1
        self.rec = None
        self.endpoints: LiveEndpoints | None = None

    def start(self) -> LiveEndpoints:
        rr = self.rr
        analytics_off_unless_chosen()
        self.rec = rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"serve-{uuid.uuid4().hex[:8]}")
        try:
            # On the given address only (Rerun's own default is every interface), and to a file too if asked.
            sinks = [rr.GrpcServerSink(bind_ip=self.host, port=self.grpc_port)]
            if self.save_to is not None:
                self.save_to.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(self.save_to)))
            rec.set_sinks(*sinks, default_blueprint=blueprint())
            grpc_url = sinks[0].uri
            if self.web_viewer:
                rr.serve_web_viewer(web_port=self.web_port, open_browser=False, connect_to=grpc_url)
        except Exception as exc:                      # noqa: BLE001: a taken port, mostly
            raise VizUnavailable(f"cannot serve the 3D view on ports {self.grpc_port}/{self.web_port}: {exc}") from None
        grpc_url = grpc_url.replace("0.0.0.0", self.host)
        web_url = f"http://{self.host}:{self.web_port}/?url={grpc_url.replace('+', '%2B')}"
        self.endpoints = LiveEndpoints(grpc_url, web_url)
        log_static(rec, self.geometry)
        self._thread = threading.Thread(target=self._run, name="rerun-live-view", daemon=True)
        self._thread.start()
        return self.endpoints

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.rec is not None:
            self.flush()
            self.rec.flush()
            self.rec.disconnect()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                if self.read_once() and len(self._snapshots) >= self.batch:
                    self.flush()
            except Exception as exc:                  # noqa: BLE001: the view must never stop the vehicle
                print(f"3D view: {type(exc).__name__}: {exc}; the live view stops", file=sys.stderr)
                return

    def read_once(self) -> bool:
        """Keep the latest snapshot if it is new (and a new prediction); True if there was one."""
        snap = self.telemetry()
        if snap is None or snap.tick == self._last_tick:
            return False
        self._last_tick = snap.tick
        self._snapshots.append(snap)
        prediction = self.prediction()
        if prediction is not None and prediction.window != self._last_window:
            self._last_window = prediction.window
            self._predictions.append(prediction)
        return True

    def flush(self) -> None:
        """Send the snapshots kept so far as one batch of columns."""
        snaps, self._snapshots = self._snapshots, []
        if not snaps:
            return
        t = np.array([s.time_s for s in snaps])

        def series(values, keep=None):
            keep = np.ones(len(snaps), bool) if keep is None else keep
            return Series(t[keep], np.array([v for v, k in zip(values, keep) if k]))

        position = series([s.position for s in snaps])
        has_ref = np.array([s.ref_position is not None for s in snaps])
        has_source = np.array([s.allocation_source >= 0 for s in snaps])
        track = FlightTrack(position, series([s.attitude for s in snaps]), series([s.motor_thrust for s in snaps]),
                            dt=self.dt, name="live")
        if has_ref.any():
            track.ref_position = series([s.ref_position for s in snaps], has_ref)
            track.ref_attitude = series([s.ref_attitude for s in snaps], has_ref)
            track.position_error = Series(track.ref_position.t, np.linalg.norm(
                track.ref_position.values - position.values[has_ref], axis=1))
        if has_source.any():
            track.allocation_source = series([float(s.allocation_source) for s in snaps], has_source)
        predictions, self._predictions = self._predictions, []
        if predictions:
            track.predictions = predictions
            track.solve_time_ms = Series(np.array([p.start_tick * self.dt for p in predictions]),
                                         np.array([p.solve_time_s * 1e3 for p in predictions]))
        send_track(self.rec, track, self.geometry, trail_before=self._trail)
        keep = np.concatenate([self._trail.t, t]) > t[-1] - TRAIL_S
        self._trail = Series(np.concatenate([self._trail.t, t])[keep],
                             np.concatenate([self._trail.values, position.values])[keep])
        self.frames += len(snaps)


def wait_for_port(host: str, port: int, timeout: float = 10.0) -> bool:
    """True once something accepts TCP connections there (the web viewer's server starting)."""
    import socket
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex((host, port)) == 0:
                return True
        time.sleep(0.1)
    return False

"""The 3D view (sitl/viz.py, sitl/replay.py; docs/viz.md), read back with Rerun's own reader
(rerun.chunk.RrdReader of the pinned rerun-sdk), against the run's log.npz and the ULog itself."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from repo import TESTS

rr = pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")
pytest.importorskip("datafusion", reason="reading recordings back needs rerun-sdk[catalog] (the test extra)")

from rerun.chunk import RrdReader  # noqa: E402

from flightstack.vehicle.params import load_vehicle  # noqa: E402
from sitl import viz  # noqa: E402
from sitl.cli import main  # noqa: E402

sys.path.insert(0, str(TESTS))
from headless_browser import HeadlessChromium, chromium_path  # noqa: E402

VEHICLE = load_vehicle()
DT = VEHICLE.dt


def _column(path: Path, entity: str, component: str, index: str = viz.TIMELINE):
    """(times [s], values) of one component of one entity, as Rerun reads the file back."""
    store = RrdReader(path).stream().collect()
    table = store.reader(index=index, contents=entity).to_arrow_table()
    name = f"{entity}:{component}"
    values = table.column(name).to_pylist()
    times = np.array([t.total_seconds() if t is not None else np.nan for t in table.column(index).to_pylist()]) \
        if index is not None else None
    keep = [i for i, v in enumerate(values) if v is not None]
    return (times[keep] if times is not None else None), [values[i] for i in keep]


def _static(path: Path, entity: str, component: str):
    store = RrdReader(path).stream().collect()
    table = store.reader(index=None, contents=entity).to_arrow_table()
    return table.column(f"{entity}:{component}").to_pylist()[0]


@pytest.fixture(scope="module")
def cilqr_run(tmp_path_factory):
    """A short CiLQR run through the command line, with --viz (writes log.npz, log.ulg, recording.rrd)."""
    out = tmp_path_factory.mktemp("viz_run")
    assert main(["run", "--scenario", "paper", "--allocator", "cilqr", "--duration", "0.6", "--out", str(out),
                 "--viz", "--quiet", "--log-profile", "high-rate"]) == 0
    return out


def test_run_recording_has_the_logs_poses_at_several_times(cilqr_run):
    log = np.load(cilqr_run / "log.npz")
    path = cilqr_run / "recording.rrd"
    t, translations = _column(path, "/world/vehicle", "Transform3D:translation")
    _, matrices = _column(path, "/world/vehicle", "Transform3D:mat3x3")
    every = int(round(1.0 / (viz.DEFAULT_RATE_HZ * DT)))
    assert len(t) == len(range(0, len(log["t"]), every))
    for row in (0, 7, len(t) // 2, len(t) - 1):                  # several times, by the time the reader gives
        tick = int(round(t[row] / DT))
        assert tick % every == 0
        np.testing.assert_allclose(translations[row][0], log["position"][tick], rtol=0, atol=1e-6)
        R = np.array(matrices[row][0]).reshape(3, 3, order="F")   # Rerun stores the matrix by columns
        np.testing.assert_allclose(R, log["attitude"][tick], atol=1e-6)
    # the reference pose and the position error are the log's too
    t_ref, ref = _column(path, "/world/reference", "Transform3D:translation")
    tick = int(round(t_ref[-1] / DT))
    np.testing.assert_allclose(ref[-1][0], log["ref_position"][tick], atol=1e-6)
    t_err, err = _column(path, "/plots/position_error", "Scalars:scalars")
    tick = int(round(t_err[5] / DT))
    assert err[5][0] == pytest.approx(np.linalg.norm(log["ref_position"][tick] - log["position"][tick]), abs=1e-6)


def test_eight_thrust_arrows_per_step_scaled_and_coloured_by_the_bounds(cilqr_run):
    log = np.load(cilqr_run / "log.npz")
    path = cilqr_run / "recording.rrd"
    t, vectors = _column(path, "/world/vehicle/thrust", "Arrows3D:vectors")
    _, colours = _column(path, "/world/vehicle/thrust", "Arrows3D:colors")
    origins = np.array(_static(path, "/world/vehicle/thrust", "Arrows3D:origins"))
    geometry = viz.VehicleGeometry.of(VEHICLE)
    assert len(vectors) == len(t) > 10
    assert all(len(v) == VEHICLE.rotor_count == 8 for v in vectors)
    np.testing.assert_allclose(origins, geometry.rotor_positions, atol=1e-6)
    # each rotor's arrow: its thrust axis times u_act / u_max (independent: the allocation matrix's columns)
    axes = (VEHICLE.allocation_matrix[:3] / np.linalg.norm(VEHICLE.allocation_matrix[:3], axis=0)).T
    for row in (1, len(t) - 1):
        tick = int(round(t[row] / DT))
        expected = (log["u_act"][tick] / VEHICLE.thrust_max * viz.ARROW_LENGTH_M)[:, None] * axes
        np.testing.assert_allclose(np.array(vectors[row]), expected, atol=1e-6)
    # colours: a motor on a bound is red, one midway green (packed RGBA)
    rgba = np.array(colours[len(t) // 2], dtype=np.uint32)
    red = (rgba >> 24) & 0xFF
    tick = int(round(t[len(t) // 2] / DT))
    fraction = log["u_act"][tick] / VEHICLE.thrust_max
    for i in range(8):
        if min(fraction[i], 1 - fraction[i]) < 0.01:
            assert red[i] > 200
        if 0.4 < fraction[i] < 0.6:
            assert red[i] < 100


def test_the_motor_geometry_is_the_vehicle_files():
    """Drawn rotor positions reproduce the file's allocation columns: r x u + kappa u = m with r on
    the thrust line nearest the centre (r . u = 0), here for the cube octorotor (geometry form)."""
    cube = load_vehicle("cube_octo")
    g = viz.VehicleGeometry.of(cube)
    A = cube.allocation_matrix
    for i in range(cube.rotor_count):
        u, m = A[:3, i] / np.linalg.norm(A[:3, i]), A[3:, i]        # the file's axes are unit to 5e-3
        kappa = m @ u
        np.testing.assert_allclose(np.cross(g.rotor_positions[i], u) + kappa * u, m, atol=1e-9)
        assert abs(g.rotor_positions[i] @ u) < 1e-9


def test_cilqr_predictions_are_recorded_and_start_where_the_vehicle_is(cilqr_run):
    log = np.load(cilqr_run / "log.npz")
    path = cilqr_run / "recording.rrd"
    t, strips = _column(path, "/world/prediction", "LineStrips3D:strips")
    assert len(strips) >= 10                                      # 0.6 s: a plan per 40 ms window
    inside = np.flatnonzero(np.round(t / DT) < len(log["t"]))    # the last plan is for the window after the run
    for row in (inside[0], inside[-1]):
        strip = np.array(strips[row][0])
        assert strip.shape == (301, 3)                            # the horizon's h + 1 states
        tick = int(round(t[row] / DT))
        # the predicted start state is the state at the plan's first tick (model = plant here)
        assert np.linalg.norm(strip[0] - log["position"][tick]) < 1e-3
    t_solve, solve = _column(path, "/plots/solve_time_ms", "Scalars:scalars")
    assert len(solve) == len(strips) and all(s[0] > 0 for s in solve)


def test_the_recording_carries_the_default_blueprint(cilqr_run):
    reader = RrdReader(cilqr_run / "recording.rrd")
    assert len(reader.blueprints()) == 1
    store = reader.stream(store=reader.blueprints()[0]).collect()
    table = store.reader(index="blueprint").to_arrow_table()      # the blueprint's own timeline
    views = {}
    for name in table.column_names:
        if name.endswith(":ViewBlueprint:class_identifier"):
            entity = name.split(":")[0]
            views[entity] = table.column(name).to_pylist()[0][0]
    origins = {table.column(f"{e}:ViewBlueprint:space_origin").to_pylist()[0][0]: kind for e, kind in views.items()}
    assert origins == {"world": "3D", "plots/position_error": "TimeSeries", "plots/u_act": "TimeSeries",
                       "plots/allocation_source": "TimeSeries", "plots/solve_time_ms": "TimeSeries"}


def test_ulog_replay_gives_the_ulogs_poses(cilqr_run, tmp_path):
    from pyulog import ULog
    out = tmp_path / "replay.rrd"
    assert main(["replay", str(cilqr_run / "log.ulg"), "--rrd", str(out)]) == 0
    ulog = ULog(str(cilqr_run / "log.ulg"))
    lp = next(d for d in ulog.data_list if d.name == "vehicle_local_position").data
    t, translations = _column(out, "/world/vehicle", "Transform3D:translation")
    np.testing.assert_allclose(t, lp["timestamp"] * 1e-6, atol=1e-9)
    enu = np.stack([lp["y"], lp["x"], -lp["z"]], axis=1)          # NED -> ENU, by hand
    np.testing.assert_allclose(np.array([v[0] for v in translations]), enu, atol=1e-6)
    # ... and they are the flight's: log.npz at the same ticks (float32 in the ULog)
    log = np.load(cilqr_run / "log.npz")
    ticks = np.round(t / DT).astype(int)
    np.testing.assert_allclose(enu, log["position"][ticks], atol=1e-5)
    t_att, matrices = _column(out, "/world/vehicle", "Transform3D:mat3x3")
    ticks = np.round(t_att / DT).astype(int)
    for row in (0, len(ticks) // 2, len(ticks) - 1):
        R = np.array(matrices[row][0]).reshape(3, 3, order="F")
        np.testing.assert_allclose(R, log["attitude"][ticks[row]], atol=1e-5)
    _, vectors = _column(out, "/world/vehicle/thrust", "Arrows3D:vectors")
    assert all(len(v) == 8 for v in vectors)


def test_replay_refuses_what_it_cannot_draw(tmp_path, capsys):
    not_a_log = tmp_path / "x.ulg"
    not_a_log.write_bytes(b"hello")
    assert main(["replay", str(not_a_log)]) == 2
    assert "not a readable ULog" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.ulg")]) == 2
    assert main(["run", "--duration", "0.1", "--viz", "--quiet"]) == 2     # --viz needs --out
    assert "--out" in capsys.readouterr().err


def test_analytics_are_off_unless_the_user_chose(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.delenv(viz.ANALYTICS_OPT_IN_ENV, raising=False)
    written = viz.analytics_off_unless_chosen()
    assert written == tmp_path / "config" / "rerun" / "analytics.json"
    cli = Path(sys.executable).parent / "rerun"
    if cli.exists():                                  # Rerun itself reads it as disabled
        shown = subprocess.run([str(cli), "analytics", "config"], capture_output=True, text=True, timeout=60,
                               env={**os.environ}).stdout
        assert json.loads(shown[shown.index("{"):])["analytics_enabled"] is False
    assert viz.analytics_off_unless_chosen() is None                  # a choice made is left alone
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "other"))
    monkeypatch.setenv(viz.ANALYTICS_OPT_IN_ENV, "1")
    assert viz.analytics_off_unless_chosen() is None and not (tmp_path / "other").exists()


class _Replayed:
    """Telemetry snapshots of a run's log, one per call as the served vehicle publishes them."""

    def __init__(self, log, every: int = 5) -> None:
        from flightstack.messages import TelemetrySnapshot
        self.rows = [TelemetrySnapshot(
            k, k * DT, log["position"][k], log["velocity"][k], log["attitude"][k], log["angular_velocity"][k],
            log["u_act"][k], log["u_cmd"][k], True, "OFFBOARD", False, 0, 0, "cilqr", 0.0,
            ref_position=log["ref_position"][k], ref_attitude=log["ref_attitude"][k],
            allocation_source=int(log["alloc_source"][k])) for k in range(0, len(log["t"]), every)]
        self.i = 0

    def __call__(self):
        snap = self.rows[min(self.i, len(self.rows) - 1)]
        self.i += 1
        return snap


def test_live_view_sends_the_snapshots_it_reads(cilqr_run, tmp_path):
    """The live view, recorded to a file beside its gRPC server: the poses are the snapshots'."""
    log = np.load(cilqr_run / "log.npz")
    telemetry = _Replayed(log)
    saved = tmp_path / "live.rrd"
    view = viz.LiveView(VEHICLE, telemetry, grpc_port=_free_port(), web_viewer=False, save_to=saved, batch=4)
    view.start()
    view._stop.set()                                   # drive it by hand, deterministically
    view._thread.join()
    for _ in range(len(telemetry.rows) + 3):           # the last snapshot repeats: not sent twice
        if view.read_once() and len(view._snapshots) >= view.batch:
            view.flush()
    view.stop()
    assert view.frames == len(telemetry.rows)
    t, translations = _column(saved, "/world/vehicle", "Transform3D:translation")
    assert len(t) == len(telemetry.rows)
    for row in (0, len(t) // 2, len(t) - 1):
        tick = int(round(t[row] / DT))
        np.testing.assert_allclose(translations[row][0], log["position"][tick], atol=1e-6)
    _, vectors = _column(saved, "/world/vehicle/thrust", "Arrows3D:vectors")
    assert all(len(v) == 8 for v in vectors)
    t_trail, trails = _column(saved, "/world/trail", "LineStrips3D:strips")
    last = np.array(trails[-1][0])                     # the trail runs across batches up to the vehicle
    assert len(last) == len(t) and np.allclose(last[-1], translations[-1][0], atol=1e-6)


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


VEHICLE_PIXELS = 300


def _vehicle_pixels(png: bytes) -> int:
    """Strongly coloured pixels in the 3D panel (the rotors, the arrows and the trail: the ground grid,
    the background and a loading or empty viewer are grey, saturation < 30): left of the time
    series, above the time panel. The vehicle of the test's flight gives about a thousand."""
    from PIL import Image
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w, _ = image.shape
    panel = image[int(0.08 * h):int(0.60 * h), int(0.16 * w):int(0.52 * w)]
    saturation = panel.max(axis=2) - panel.min(axis=2)
    return int((saturation > 60).sum())


@pytest.mark.slow
@pytest.mark.skipif(chromium_path() is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_the_web_viewer_shows_the_vehicle(cilqr_run):
    """The live view's web viewer in headless Chromium (SwiftShader WebGL): its 3D panel is not
    blank once the vehicle streams (and was before any data came). The screenshot is kept in
    $VIZ_SCREENSHOT when set."""
    log = np.load(cilqr_run / "log.npz")
    telemetry = _Replayed(log)
    view = viz.LiveView(VEHICLE, telemetry, grpc_port=_free_port(), web_port=_free_port(), rate_hz=25)
    endpoints = view.start()
    try:
        assert endpoints.web_url.startswith(f"http://127.0.0.1:{view.web_port}/?url=rerun%2Bhttp://127.0.0.1:")
        assert viz.wait_for_port("127.0.0.1", view.web_port)
        with HeadlessChromium(timeout=60) as browser:
            browser.navigate(endpoints.web_url)
            deadline, pixels, png = time.monotonic() + 300, 0, b""
            while time.monotonic() < deadline and pixels < VEHICLE_PIXELS:
                time.sleep(10)
                png = browser.screenshot()
                pixels = _vehicle_pixels(png)
        if os.environ.get("VIZ_SCREENSHOT"):
            Path(os.environ["VIZ_SCREENSHOT"]).write_bytes(png)
        assert view.frames > 0
        assert pixels >= VEHICLE_PIXELS, f"the 3D panel shows no vehicle ({pixels} coloured pixels)"
    finally:
        view.stop()

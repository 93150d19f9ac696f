"""ULog flight logs of ``sitl run`` / ``sitl serve`` and their download over MAVLink.

Oracles: pyulog (PX4's reference reader) and its command-line tools for the files; the npz log of
the same run, converted to NED/FRD here with explicit index maps and scipy's rotations (not the
project's frames module); a ULog record scanner written from the spec in this file; pymavlink and
MAVSDK as download clients over real UDP.
"""

from __future__ import annotations

import csv
import errno
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mavlink_helpers import (  # sets MAVLINK20 first
    command,
    free_udp_ports,
    sim_wait,
    start_sitl,
    wait,
)
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML
from scipy.spatial.transform import Rotation

from flightstack.logging import ULogWriter
from flightstack.vehicle.params import load_vehicle
from flightstack.model import frames
from sitl.cli import main
from flightstack.logging.logger import LoggerState
from flightstack.logging.topics import LogProfile
from sitl.runner import run_scenario
from repo import REPO
from repo import pyulog_cli as _cli  # pyulog's command-line tools

pyulog = pytest.importorskip("pyulog", reason="pyulog (the ULog reader used as oracle) is not installed")

NAN = float("nan")
PX4_TOPICS = {"vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
              "vehicle_local_position_setpoint", "vehicle_attitude_setpoint", "actuator_motors",
              "control_allocator_status", "vehicle_status", "estimator_states"}
DT_US = 2000
F32 = np.float32


# -- an independent ULog record scanner (the spec: 16-byte header, then uint16 size, uint8 type) --

def scan_records(raw: bytes) -> tuple[list[tuple[int, int, bytes]], int]:
    """(offset, type, payload) of every whole record, and the offset after the last whole one."""
    assert raw[:7] == b"ULog\x01\x12\x35"
    records, pos = [], 16
    while pos + 3 <= len(raw):
        size, kind = struct.unpack_from("<HB", raw, pos)
        if pos + 3 + size > len(raw):
            break
        records.append((pos, kind, raw[pos + 3:pos + 3 + size]))
        pos += 3 + size
    return records, pos


def _dataset(ulog, name):
    return next(d for d in ulog.data_list if d.name == name).data


def _npz_rows(npz, timestamps):
    """Rows of the npz log at the logged ticks (row i is tick i)."""
    ticks = timestamps.astype(np.int64) // DT_US
    assert np.all(timestamps.astype(np.int64) % DT_US == 0)
    return ticks


def _ned(v):          # ENU -> NED, written out: (east, north, up) -> (north, east, down)
    return np.stack([v[:, 1], v[:, 0], -v[:, 2]], axis=1)


def _frd(v):          # FLU -> FRD
    return np.stack([v[:, 0], -v[:, 1], -v[:, 2]], axis=1)


def _q_ned_frd(R_enu_flu):
    """PX4's quaternion (w, x, y, z) of the body FRD -> NED attitude, by scipy."""
    M = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], float)
    F = np.diag([1.0, -1.0, -1.0])
    xyzw = Rotation.from_matrix(M @ R_enu_flu @ F).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def _same_rotation(q_logged, q_expected, atol=2e-6):
    sign = np.sign(np.sum(q_logged * q_expected, axis=1))[:, None]
    np.testing.assert_allclose(q_logged, sign * q_expected, atol=atol)


# -- sitl run: the file against the npz of the same run ---------------------------------------

@pytest.fixture(scope="module")
def scenario_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = subprocess.run([sys.executable, "-m", "sitl", "run", "--duration", "2", "--quiet", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    with np.load(out / "log.npz") as npz:
        log = {k: npz[k] for k in npz.files}
    return out / "log.ulg", log


def test_run_ulog_has_px4_topics_and_the_npz_values_in_ned(scenario_run):
    path, log = scenario_run
    ulog = pyulog.ULog(str(path))
    names = {d.name for d in ulog.data_list}
    assert PX4_TOPICS <= names, PX4_TOPICS - names
    vehicle = load_vehicle()

    pos = _dataset(ulog, "vehicle_local_position")
    k = _npz_rows(log, pos["timestamp"])
    np.testing.assert_array_equal(np.diff(pos["timestamp"]), 100_000)          # PX4 default: 100 ms
    for field, column in zip("xyz", _ned(log["position"][k]).T):
        np.testing.assert_array_equal(pos[field], column.astype(F32))
    for field, column in zip(("vx", "vy", "vz"), _ned(log["velocity"][k]).T):
        np.testing.assert_array_equal(pos[field], column.astype(F32))

    att = _dataset(ulog, "vehicle_attitude")
    np.testing.assert_array_equal(np.diff(att["timestamp"]), 50_000)
    k = _npz_rows(log, att["timestamp"])
    q = np.stack([att[f"q[{i}]"] for i in range(4)], axis=1)
    _same_rotation(q, _q_ned_frd(log["attitude"][k]))

    rates = _dataset(ulog, "vehicle_angular_velocity")
    np.testing.assert_array_equal(np.diff(rates["timestamp"]), 20_000)
    k = _npz_rows(log, rates["timestamp"])
    for i, column in enumerate(_frd(log["angular_velocity"][k]).T):
        np.testing.assert_array_equal(rates[f"xyz[{i}]"], column.astype(F32))

    sp = _dataset(ulog, "vehicle_local_position_setpoint")
    k = _npz_rows(log, sp["timestamp"])
    for field, column in zip("xyz", _ned(log["ref_position"][k]).T):
        np.testing.assert_array_equal(sp[field], column.astype(F32))
    att_sp = _dataset(ulog, "vehicle_attitude_setpoint")
    k = _npz_rows(log, att_sp["timestamp"])
    _same_rotation(np.stack([att_sp[f"q_d[{i}]"] for i in range(4)], axis=1), _q_ned_frd(log["ref_attitude"][k]))

    motors = _dataset(ulog, "actuator_motors")
    np.testing.assert_array_equal(np.diff(motors["timestamp"]), 100_000)
    k = _npz_rows(log, motors["timestamp"])
    for i in range(8):
        np.testing.assert_array_equal(motors[f"control[{i}]"], (log["u_cmd"][k, i] / vehicle.thrust_max[i]).astype(F32))
    assert np.all(np.isnan(motors["control[8]"]))

    alloc = _dataset(ulog, "control_allocator_status")
    np.testing.assert_array_equal(np.diff(alloc["timestamp"]), 200_000)
    k = _npz_rows(log, alloc["timestamp"])
    made = log["u_cmd"][k] @ vehicle.allocation_matrix.T            # the wrench the thrusts make (body FLU)
    missing = log["wrench_request"][k] - made
    for i in range(3):
        np.testing.assert_allclose(alloc[f"allocated_thrust[{i}]"], _frd(made[:, :3])[:, i], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(alloc[f"unallocated_torque[{i}]"], _frd(missing[:, 3:])[:, i], atol=1e-5)
    # the paper scenario is feasible: every logged tick made its wrench
    assert np.all(alloc["torque_setpoint_achieved"]) and np.all(alloc["thrust_setpoint_achieved"])
    np.testing.assert_array_equal(alloc["allocation_status"], log["alloc_status"][k])

    status = _dataset(ulog, "vehicle_status")
    assert status["arming_state"][0] == 2 and status["nav_state"][0] == 14       # ARMED, OFFBOARD


def test_run_ulog_timestamps_params_messages(scenario_run):
    path, _ = scenario_run
    ulog = pyulog.ULog(str(path))
    for data in ulog.data_list:
        assert np.all(np.diff(data.data["timestamp"].astype(np.int64)) > 0), data.name
    # records are interleaved in time order across topics (raw scan, not pyulog's per-topic view)
    records, _ = scan_records(path.read_bytes())
    stamps = [struct.unpack_from("<Q", p, 2)[0] for _, kind, p in records if kind == ord("D")]
    assert np.all(np.diff(stamps) >= 0)
    assert ulog.initial_parameters["CA_ALLOCATOR"] == 0 and ulog.initial_parameters["SDLOG_PROFILE"] == 1
    texts = [m.message for m in ulog.logged_messages]
    assert any("scenario paper started" in t for t in texts) and any("ended" in t for t in texts)
    for key in ("sys_name", "ver_hw", "ver_sw", "sys_uuid"):
        assert ulog.msg_info_dict.get(key), key


def test_run_ulog_reads_with_ulog_info_and_ulog2csv(scenario_run, tmp_path):
    path, log = scenario_run
    info = subprocess.run([_cli("ulog_info"), str(path)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "vehicle_local_position" in info.stdout and "control_allocator_status" in info.stdout
    conv = subprocess.run([_cli("ulog2csv"), "-o", str(tmp_path), str(path)], capture_output=True, text=True,
                          timeout=60)
    assert conv.returncode == 0, conv.stderr
    with (tmp_path / "log_vehicle_local_position_0.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 20                                 # 2 s at 10 Hz
    assert float(rows[5]["z"]) == pytest.approx(-log["position"][5 * 50, 2], abs=1e-5)


def test_high_rate_profile_logs_the_allocator_every_tick(tmp_path):
    path = tmp_path / "high.ulg"
    result = run_scenario("paper", "mbno", duration=0.2, ulog_path=path, log_profile=LogProfile.HIGH_RATE)
    ulog = pyulog.ULog(str(path))
    ticks = len(result.log["t"])
    for name in ("actuator_motors", "control_allocator_status", "vehicle_attitude", "vehicle_angular_velocity"):
        data = _dataset(ulog, name)
        assert len(data["timestamp"]) == ticks, name
        np.testing.assert_array_equal(np.diff(data["timestamp"]), DT_US)
    motors = _dataset(ulog, "actuator_motors")
    u = result.log["u_cmd"][:, 3] / load_vehicle().thrust_max[3]
    np.testing.assert_array_equal(motors["control[3]"], u.astype(F32))
    assert ulog.initial_parameters["SDLOG_PROFILE"] == 17


# -- sitl serve: a flight killed with SIGKILL ---------------------------------------------------

def _arm(conn, timeout: float = 20.0) -> None:
    """Arm as a ground station does: the first heartbeat can come before the first state estimate
    (arming is denied until there is one), so ask again until it is accepted."""
    deadline = time.monotonic() + timeout
    while command(conn, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != ML.MAV_RESULT_ACCEPTED:
        assert time.monotonic() < deadline, "arming stayed denied"
        time.sleep(0.2)


def test_served_flight_killed_with_sigkill_leaves_a_readable_log(tmp_path):
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    log_dir = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "serve", "--quiet", "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local),
         "--api-port", str(api), "--api-local-port", str(api_local), "--tlog", str(tmp_path / "t.tlog"),
         "--log-dir", str(log_dir)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
    try:
        wait(conn, "HEARTBEAT", timeout=300)
        conn.target_system, conn.target_component = 1, 1
        _arm(conn)
        assert command(conn, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN,
                       frames.HOME_ALT_M + 2.0).result == ML.MAV_RESULT_ACCEPTED
        wait(conn, "LOCAL_POSITION_NED", lambda m: m.z < -1.0, timeout=30)
        os.kill(proc.pid, signal.SIGKILL)                     # mid-flight, no chance to close the file
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        conn.close()
    files = sorted(log_dir.rglob("*.ulg"))
    assert len(files) == 1
    assert files[0].parent.name.count("-") == 2                 # log/YYYY-MM-DD/HH_MM_SS.ulg
    raw = files[0].read_bytes()
    records, end = scan_records(raw)
    ulog = pyulog.ULog(str(files[0]))
    whole_data = sum(1 for _, kind, _ in records if kind == ord("D"))
    assert sum(len(d.data["timestamp"]) for d in ulog.data_list) == whole_data   # up to the last whole record
    assert len(raw) - end < 3 + max(len(p) for _, _, p in records)
    pos = _dataset(ulog, "vehicle_local_position")
    assert pos["z"].min() < -0.8                               # logged in flight (NED: up is negative z)
    assert np.all(np.diff(pos["timestamp"].astype(np.int64)) > 0)
    assert "MPC_XY_VEL_MAX" in ulog.initial_parameters
    assert any("Armed" in m.message for m in ulog.logged_messages)


# -- log download over MAVLink -----------------------------------------------------------------

def _big_old_log(log_dir: Path) -> Path:
    """A 'previous flight' of ~600 kB, so that a download takes long enough to time."""
    path = log_dir / "2000-01-01" / "00_00_00.ulg"
    path.parent.mkdir(parents=True)
    with ULogWriter(path) as log:
        log.add_format("actuator_motors", [("float[12]", "control")])
        msg_id = log.subscribe("actuator_motors")
        rng = np.random.default_rng(1)
        for k in range(10_000):
            log.write(msg_id, k * DT_US, [rng.random(12)])
    return path


def _arm_wait_disarm(server, gcs, seconds: float) -> None:
    """A flight on the ground: arm, ``seconds`` of simulated time, disarm, until its log is closed."""
    wait(gcs, "HEARTBEAT", timeout=60)
    gcs.target_system, gcs.target_component = 1, 1
    _arm(gcs)
    sim_wait(server, seconds)
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ML.MAV_RESULT_ACCEPTED
    deadline = time.monotonic() + 10
    while server.flight_log.active_path is not None or not server.flight_log.files:
        assert time.monotonic() < deadline, "the flight's log did not close"
        time.sleep(0.05)


@pytest.fixture(scope="module", params=["thread", "process"])
def served_logs(tmp_path_factory, request):
    """A served vehicle with two finished logs, its bridge in a thread or in its own process."""
    tmp = tmp_path_factory.mktemp("serve")
    log_dir = tmp / "logs"
    log_dir.mkdir()
    big = _big_old_log(log_dir)
    server, gcs = start_sitl(tmp, speed=4.0, log_dir=str(log_dir), bridge=request.param)
    _arm_wait_disarm(server, gcs, 2.0)
    yield server, gcs, [big, server.flight_log.files[-1]]
    server.stop()
    gcs.close()


def _drain(conn) -> None:
    """Read what queued while the test looked elsewhere: a full socket buffer drops the answers."""
    while conn.recv_match(blocking=False) is not None:
        pass


def _list(conn) -> list:
    _drain(conn)
    conn.mav.log_request_list_send(1, 1, 0, 0xFFFF)
    first = wait(conn, "LOG_ENTRY", timeout=5)
    entries = {first.id: first}
    while len(entries) < first.num_logs:
        e = wait(conn, "LOG_ENTRY", timeout=5)
        entries[e.id] = e
    return [entries[i] for i in sorted(entries)] if first.num_logs else []


def _download_pymavlink(conn, entry) -> bytes:
    """As QGroundControl does: ask for the whole file, then re-request the gaps."""
    data: dict[int, bytes] = {}
    _drain(conn)
    conn.mav.log_request_data_send(1, 1, entry.id, 0, 0xFFFFFFFF)
    while True:
        msg = conn.recv_match(type="LOG_DATA", blocking=True, timeout=0.5)
        if msg is not None:
            if msg.id == entry.id and msg.count:
                data[msg.ofs] = bytes(msg.data[:msg.count])
            continue
        have = sorted(data)
        gaps, pos = [], 0
        for ofs in have:
            if ofs > pos:
                gaps.append((pos, ofs - pos))
            pos = max(pos, ofs + len(data[ofs]))
        if pos < entry.size:
            gaps.append((pos, entry.size - pos))
        if not gaps:
            break
        for ofs, count in gaps[:10]:
            conn.mav.log_request_data_send(1, 1, entry.id, ofs, count)
    conn.mav.log_request_end_send(1, 1)
    return b"".join(data[o] for o in sorted(data))


def test_log_download_with_pymavlink_is_byte_identical(served_logs):
    server, gcs, paths = served_logs
    entries = _list(gcs)
    assert [e.size for e in entries] == [p.stat().st_size for p in paths]
    assert entries[0].num_logs == 2 and entries[0].last_log_num == 1
    for entry, path in zip(entries, paths):
        t0 = time.monotonic()
        got = _download_pymavlink(gcs, entry)
        took = time.monotonic() - t0
        print(f"\npymavlink: log {entry.id} {len(got)} bytes in {took:.2f} s ({len(got) / took / 1e3:.0f} kB/s)")
        assert got == path.read_bytes()
    # pyulog reads the flight that was downloaded
    ulog = pyulog.ULog(str(paths[1]))
    assert any(m.message == "Armed" for m in ulog.logged_messages)


def test_log_download_with_mavsdk_is_byte_identical(served_logs, tmp_path):
    mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK (pip install 'mavsdk>=4') is not installed")
    from mavsdk.plugins.log_files.log_files import LogFiles, LogFilesResult

    server, _, paths = served_logs
    drone = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        drone.add_any_connection(f"udpin://127.0.0.1:{server.config.api_port}")
        system = drone.first_autopilot(30.0)
        assert system is not None, "MAVSDK found no autopilot"
        plugin = LogFiles(system)
        entries = plugin.get_entries()
        assert [e.size_bytes for e in entries] == [p.stat().st_size for p in paths]
        for entry, path in zip(entries, paths):
            target = tmp_path / f"mavsdk_{entry.id}.ulg"
            done, results = threading.Event(), []

            def on_progress(result, progress, _ud):
                if result != LogFilesResult.NEXT:
                    results.append(result)
                    done.set()

            t0 = time.monotonic()
            plugin.download_log_file_async(entry, str(target), on_progress)
            assert done.wait(120), "MAVSDK download did not finish"
            took = time.monotonic() - t0
            assert results == [LogFilesResult.SUCCESS]
            got = target.read_bytes()
            print(f"\nMAVSDK: log {entry.id} {len(got)} bytes in {took:.2f} s ({len(got) / took / 1e3:.0f} kB/s)")
            assert got == path.read_bytes()
    finally:
        drone.destroy()


def test_log_erase_empties_the_list(served_logs):
    server, gcs, paths = served_logs
    assert len(_list(gcs)) == 2
    gcs.mav.log_erase_send(1, 1)
    deadline = time.monotonic() + 5
    while any(p.exists() for p in paths):
        assert time.monotonic() < deadline, "LOG_ERASE did not erase"
        time.sleep(0.05)
    assert _list(gcs) == []
    assert not list(Path(server.config.log_dir).rglob("*.ulg"))


def test_bad_log_request_is_rejected_and_counted(served_logs):
    server, gcs, _ = served_logs
    before = server.bridge.counters["log_requests_rejected"]
    _drain(gcs)
    gcs.mav.log_request_data_send(1, 1, 999, 0, 90)
    text = wait(gcs, "STATUSTEXT", lambda m: "log 999" in m.text, timeout=5)
    assert text.severity == ML.MAV_SEVERITY_WARNING
    deadline = time.monotonic() + 3                 # a bridge process reports its counters twice a second
    while server.bridge.counters["log_requests_rejected"] != before + 1 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert server.bridge.counters["log_requests_rejected"] == before + 1


# -- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("command_args", [["serve", "--quiet"], ["run", "--quiet", "--duration", "0.1"]])
def test_unwritable_log_dir_is_a_one_line_error(tmp_path, capsys, command_args):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    option = "--log-dir" if command_args[0] == "serve" else "--out"
    assert main(command_args + [option, str(blocker / "logs")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:") and str(blocker) in err


class FullDisk:
    """A file that takes ``room`` bytes, then fails as a full disk does."""

    def __init__(self, path: Path, room: int) -> None:
        self._file, self.room = open(path, "wb"), room

    def write(self, data) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self._file.write(data)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


@pytest.mark.parametrize("bridge", ["thread", "process"])
def test_full_disk_stops_logging_with_a_statustext_not_the_flight(tmp_path, bridge):
    server, gcs = start_sitl(tmp_path, speed=2.0, log_dir=str(tmp_path / "logs"), bridge=bridge)
    try:
        server.flight_log.opener = lambda path: FullDisk(path, room=20_000)
        wait(gcs, "HEARTBEAT", timeout=60)
        gcs.target_system, gcs.target_component = 1, 1
        _arm(gcs)
        assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN,
                       frames.HOME_ALT_M + 2.0).result == ML.MAV_RESULT_ACCEPTED
        text = wait(gcs, "STATUSTEXT", lambda m: "Logging stopped" in m.text, timeout=30)
        assert text.severity == ML.MAV_SEVERITY_CRITICAL and "No space left" in text.text
        assert server.flight_log.state == LoggerState.FAILED
        tick = server.tick
        sim_wait(server, 2.0)                                   # the loop keeps ticking, the vehicle flying
        assert server.tick >= tick + 1000
        assert wait(gcs, "LOCAL_POSITION_NED", lambda m: m.z < -1.0, timeout=30)
        assert server.commander.armed
        # what did fit is a readable log
        ulog = pyulog.ULog(str(server.flight_log.files[0]))
        assert len(_dataset(ulog, "vehicle_local_position")["timestamp"]) > 0
    finally:
        server.stop()
        gcs.close()


def test_flight_log_with_the_bridge_in_its_own_process(tmp_path):
    """Every flight is logged with the bridge in its own process, its STATUSTEXTs too."""
    server, gcs = start_sitl(tmp_path, speed=4.0, bridge="process", log_dir=str(tmp_path / "logs"))
    try:
        _arm_wait_disarm(server, gcs, 1.0)
    finally:
        server.stop()
        gcs.close()
    ulog = pyulog.ULog(str(server.flight_log.files[0]))
    status = _dataset(ulog, "vehicle_status")
    assert list(status["arming_state"][[0, -1]]) == [2, 1]            # armed at the start, disarmed at the end
    assert len(_dataset(ulog, "vehicle_local_position")["timestamp"]) >= 9
    assert any("Armed" in m.message for m in ulog.logged_messages)


def test_vehicle_type_is_mavlinks_octorotor():
    """The logger names the vehicle type without importing pymavlink; the number is MAVLink's."""
    from pymavlink.dialects.v20 import common as mavlink

    from flightstack.logging.topics import MAV_TYPE_OCTOROTOR
    assert MAV_TYPE_OCTOROTOR == mavlink.MAV_TYPE_OCTOROTOR

"""The ULog writer, checked against pyulog (PX4's reference reader) as the oracle."""

from __future__ import annotations

import csv
import io
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from repo import pyulog_cli as _cli  # pyulog's command-line tools

from flightstack.logging.ulog import (
    HEADER_MAGIC,
    RECORD_HEADER,
    LogLevel,
    MsgType,
    ULogError,
    ULogWriter,
)

pyulog = pytest.importorskip("pyulog", reason="pyulog (the ULog reader used as oracle) is not installed")

POSITION = "vehicle_local_position"
POSITION_FIELDS = ["x", "y", "z", "vx", "vy", "vz"]
MOTORS = "actuator_motors"
N_MOTORS = 8
START_US = 1_234_567
N_SAMPLES = 20
PARAMS = {"MPC_XY_VEL_MAX": 12.5, "COM_OF_LOSS_T": 3.0, "MAV_SYS_ID": 7}
INFO = {"sys_name": "omniocta", "ver_sw": "ulog-writer-test"}
MESSAGES = [(LogLevel.INFO, "Takeoff detected"), (LogLevel.WARNING, "Offboard lost")]


def _positions(k: int) -> list[float]:
    # values that are not exact in float32, so a float64 write would show
    return [0.1 * k, -0.3 * k, -1.7 - 0.01 * k, 1 / 3, math.pi * k, -math.e]


def _motors(k: int) -> np.ndarray:
    return np.linspace(0.05, 0.95, N_MOTORS) * (1 + 0.01 * k)


def _write_flight(target: str | Path | io.BytesIO) -> tuple[ULogWriter, list[int]]:
    """A two-topic log; returns the writer and the file offset just after each DATA record."""
    log = ULogWriter(target, start_timestamp_us=START_US)
    log.add_format(POSITION, [("float", name) for name in POSITION_FIELDS])
    log.add_format(MOTORS, [("float[8]", "control")])
    for key, value in INFO.items():
        log.info(key, value)
    for name, value in PARAMS.items():
        log.param(name, value)
    position = log.subscribe(POSITION)
    motors = log.subscribe(MOTORS, multi_id=0)
    data_ends = []
    for k in range(N_SAMPLES):
        t = START_US + 4_000 * k
        log.write(position, t, dict(zip(POSITION_FIELDS, _positions(k))))
        data_ends.append(log.bytes_written)
        log.write(motors, t + 1, [_motors(k)])
        data_ends.append(log.bytes_written)
        if k in (5, 15):
            level, text = MESSAGES[k // 10]
            log.log(level, text, t + 2)
    log.close()
    return log, data_ends


@pytest.fixture
def flight_log(tmp_path: Path) -> tuple[Path, list[int]]:
    path = tmp_path / "flight.ulg"
    _, data_ends = _write_flight(path)
    return path, data_ends


def _dataset(ulog: pyulog.ULog, name: str) -> dict[str, np.ndarray] | None:
    matches = [d for d in ulog.data_list if d.name == name]
    return matches[0].data if matches else None


def test_round_trip(flight_log: tuple[Path, list[int]]) -> None:
    path, _ = flight_log
    ulog = pyulog.ULog(str(path))
    assert ulog.start_timestamp == START_US
    assert not ulog.file_corruption
    assert sorted(d.name for d in ulog.data_list) == sorted([POSITION, MOTORS])
    assert all(d.multi_id == 0 for d in ulog.data_list)

    position = _dataset(ulog, POSITION)
    assert list(position) == ["timestamp", *POSITION_FIELDS]
    expected = np.array([_positions(k) for k in range(N_SAMPLES)], dtype=np.float32)
    for i, name in enumerate(POSITION_FIELDS):
        assert position[name].dtype == np.float32
        np.testing.assert_array_equal(position[name], expected[:, i])

    motors = _dataset(ulog, MOTORS)
    assert list(motors) == ["timestamp", *(f"control[{i}]" for i in range(N_MOTORS))]
    expected = np.array([_motors(k) for k in range(N_SAMPLES)], dtype=np.float32)
    for i in range(N_MOTORS):
        np.testing.assert_array_equal(motors[f"control[{i}]"], expected[:, i])

    for data, offset in ((position, 0), (motors, 1)):
        stamps = data["timestamp"]
        assert stamps.dtype == np.uint64
        np.testing.assert_array_equal(stamps, START_US + offset + 4_000 * np.arange(N_SAMPLES))
        assert np.all(np.diff(stamps.astype(np.int64)) > 0)

    assert ulog.initial_parameters == PARAMS
    assert isinstance(ulog.initial_parameters["MAV_SYS_ID"], int)
    for key, value in INFO.items():
        assert ulog.msg_info_dict[key] == value
    logged = [(m.log_level_str(), m.message, m.timestamp) for m in ulog.logged_messages]
    assert logged == [("INFO", "Takeoff detected", START_US + 4_000 * 5 + 2),
                      ("WARNING", "Offboard lost", START_US + 4_000 * 15 + 2)]


def test_header_and_flag_bits_come_first(flight_log: tuple[Path, list[int]]) -> None:
    raw = flight_log[0].read_bytes()
    assert raw[:7] == HEADER_MAGIC == b"ULog\x01\x12\x35"
    assert raw[7] == 1
    assert int.from_bytes(raw[8:16], "little") == START_US
    size, msg_type = RECORD_HEADER.unpack_from(raw, 16)
    assert (size, msg_type) == (40, MsgType.FLAG_BITS)
    assert raw[19:19 + size] == bytes(size)
    # FORMAT records spelled as PX4's logger writes them (each field ends with ';')
    assert (b"vehicle_local_position:uint64_t timestamp;float x;float y;float z;"
            b"float vx;float vy;float vz;") in raw
    assert b"actuator_motors:uint64_t timestamp;float[8] control;" in raw


class _RecordingFile(io.BytesIO):
    def __init__(self) -> None:
        super().__init__()
        self.chunks: list[bytes] = []

    def write(self, data) -> int:  # type: ignore[override]
        self.chunks.append(bytes(data))
        return super().write(data)


def test_each_record_is_one_write_call() -> None:
    target = _RecordingFile()
    _write_flight(target)
    header, *records = target.chunks
    assert len(header) == 16
    for chunk in records:
        size, msg_type = RECORD_HEADER.unpack_from(chunk)
        assert len(chunk) == RECORD_HEADER.size + size, chr(msg_type)
    types = [chr(chunk[2]) for chunk in records]
    assert types.count("D") == 2 * N_SAMPLES and types.count("L") == len(MESSAGES)
    assert b"".join(target.chunks) == target.getvalue()


@pytest.mark.parametrize("into_record", [1, 2, 3, 5, -1])
def test_truncated_file_reads_up_to_last_whole_record(
        flight_log: tuple[Path, list[int]], tmp_path: Path, into_record: int) -> None:
    """Cut inside DATA records (record header, payload, last byte); samples = whole records."""
    path, data_ends = flight_log
    raw = path.read_bytes()
    full = pyulog.ULog(str(path))
    record_size = np.diff(data_ends).min()
    for k in (0, 3, 17, len(data_ends) - 2):
        # the cut lies inside the record that follows data end k (record_size bytes long)
        cut = data_ends[k] + (into_record % record_size)
        assert data_ends[k] < cut < data_ends[k + 1]
        cut_path = tmp_path / f"cut_{k}.ulg"
        cut_path.write_bytes(raw[:cut])
        ulog = pyulog.ULog(str(cut_path))
        whole = [end for end in data_ends if end <= cut]
        n_position = (len(whole) + 1) // 2  # DATA records alternate position, motors
        n_motors = len(whole) // 2
        for name, count in ((POSITION, n_position), (MOTORS, n_motors)):
            data = _dataset(ulog, name)
            got = 0 if data is None else len(data["timestamp"])
            assert got == count, (name, k, cut)
            reference = full.get_dataset(name).data
            for field in reference if count else ():
                np.testing.assert_array_equal(data[field], reference[field][:count])


def test_pyulog_command_line_tools(flight_log: tuple[Path, list[int]], tmp_path: Path) -> None:
    path, _ = flight_log
    info = subprocess.run([_cli("ulog_info"), str(path)], capture_output=True, text=True,
                          timeout=60, check=False)
    assert info.returncode == 0, info.stderr
    assert POSITION in info.stdout and MOTORS in info.stdout
    assert "omniocta" in info.stdout

    out = tmp_path / "csv"
    out.mkdir()
    conv = subprocess.run([_cli("ulog2csv"), "-o", str(out), str(path)], capture_output=True,
                          text=True, timeout=60, check=False)
    assert conv.returncode == 0, conv.stderr
    csv_path = out / f"{path.stem}_{POSITION}_0.csv"
    with csv_path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == N_SAMPLES
    assert float(rows[3]["x"]) == pytest.approx(float(np.float32(_positions(3)[0])))
    assert (out / f"{path.stem}_{MOTORS}_0.csv").exists()


def test_non_finite_floats_and_other_types(tmp_path: Path) -> None:
    path = tmp_path / "types.ulg"
    with ULogWriter(path) as log:
        log.add_format("mixed", [("float", "f"), ("double", "d"), ("int8", "i8"),
                                 ("uint64_t", "u64"), ("bool", "armed"), ("char[6]", "mode"),
                                 ("int16[2]", "pair")])
        msg_id = log.subscribe("mixed", multi_id=2)
        log.write(msg_id, 10, [math.nan, math.inf, -128, 2**64 - 1, True, "POSCTL", (-3, 4)])
        log.write(msg_id, 20, [-math.inf, 0.5, 127, 0, False, b"OFF", [1, 2]])
    ulog = pyulog.ULog(str(path))
    (data,) = ulog.data_list
    assert data.multi_id == 2
    values = data.data
    assert np.isnan(values["f"][0]) and values["f"][1] == -np.inf
    np.testing.assert_array_equal(values["d"], [np.inf, 0.5])
    np.testing.assert_array_equal(values["i8"], [-128, 127])
    np.testing.assert_array_equal(values["u64"], np.array([2**64 - 1, 0], dtype=np.uint64))
    np.testing.assert_array_equal(values["armed"], [1, 0])
    assert bytes(values[f"mode[{i}]"][0] for i in range(6)) == b"POSCTL"
    assert bytes(values[f"mode[{i}]"][1] for i in range(6)) == b"OFF\0\0\0"
    np.testing.assert_array_equal(values["pair[0]"], [-3, 1])
    np.testing.assert_array_equal(values["pair[1]"], [4, 2])


@pytest.fixture
def writer() -> ULogWriter:
    log = ULogWriter(io.BytesIO())
    log.add_format("pos", [("float", "x"), ("float[3]", "v"), ("uint8", "n")])
    return log


@pytest.mark.parametrize("fields, message", [
    ([("float16", "x")], "unknown type"),
    ([("float[0]", "x")], "array size"),
    ([("float", "x-y")], "illegal field name"),
    ([("float", "x"), ("double", "x")], "duplicate"),
    ([("uint32_t", "timestamp")], "timestamp"),
])
def test_bad_formats_are_rejected(writer: ULogWriter, fields, message: str) -> None:
    with pytest.raises(ULogError, match=message):
        writer.add_format("other", fields)


@pytest.mark.parametrize("values, message", [
    ([1.0, [1, 2, 3]], "expected 3 values"),
    ([1.0, [1, 2, 3], 4, 5], "expected 3 values"),
    ([1.0, [1, 2], 4], "expected 3 values, got 2"),
    ([1.0, 2.0, 4], "expected 3 values"),
    ([1.0, [1, 2, 3], 256], "out of range"),
    ([1.0, [1, 2, 3], 1.5], "not an integer"),
    (["a", [1, 2, 3], 1], "expected a number"),
    ({"x": 1.0, "v": [1, 2, 3]}, "missing fields \\['n'\\]"),
    ({"x": 1.0, "v": [1, 2, 3], "n": 1, "w": 2}, "unknown fields \\['w'\\]"),
])
def test_bad_values_are_rejected(writer: ULogWriter, values, message: str) -> None:
    msg_id = writer.subscribe("pos")
    before = writer.bytes_written
    with pytest.raises(ULogError, match=message):
        writer.write(msg_id, 0, values)
    assert writer.bytes_written == before  # nothing half-written


def test_names_and_ordering_are_checked(writer: ULogWriter) -> None:
    for bad in ("vehicle position", "pos/x", "", "ä"):
        with pytest.raises(ULogError, match="illegal format name"):
            writer.add_format(bad, [("float", "x")])
    with pytest.raises(ULogError, match="illegal key name"):
        writer.param("MPC XY", 1.0)
    with pytest.raises(ULogError, match="int32_t"):
        writer.param("BIG", 2**31)
    with pytest.raises(ULogError, match="already defined"):
        writer.add_format("pos", [("float", "x")])
    with pytest.raises(ULogError, match="unknown format"):
        writer.subscribe("nope")
    msg_id = writer.subscribe("pos")
    with pytest.raises(ULogError, match="already subscribed"):
        writer.subscribe("pos")
    assert writer.subscribe("pos", multi_id=1) == msg_id + 1
    with pytest.raises(ULogError, match="unknown msg_id"):
        writer.write(99, 0, [])
    with pytest.raises(ULogError, match="before the data section"):
        writer.param("LATE", 1)
    with pytest.raises(ULogError, match="before the data section"):
        writer.add_format("late", [("float", "x")])
    with pytest.raises(ULogError, match="unknown log level"):
        writer.log("LOUD", "text", 0)
    writer.close()
    with pytest.raises(ULogError, match="closed"):
        writer.write(msg_id, 0, [0.0, [0, 0, 0], 0])

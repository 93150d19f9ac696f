"""A small ULog writer (PX4's binary flight-log format, file version 1).

Layout of a file, as PX4's ULog spec defines it:

* header: the 7 magic bytes ``ULog\\x01\\x12\\x35``, the version byte (1) and the uint64 start
  timestamp in microseconds (16 bytes);
* definitions section: a FLAG_BITS ``B`` record first (all flags zero), then FORMAT ``F``,
  INFO ``I`` and PARAMETER ``P`` records;
* data section: ADD_LOGGED_MSG ``A`` (a subscription: msg_id, multi_id, format name), DATA ``D``
  (msg_id plus the packed fields) and LOGGING ``L`` (log level, timestamp, text) records.

Every record is ``uint16 msg_size, uint8 msg_type`` followed by ``msg_size`` bytes, little
endian, fields packed without padding. Each record goes to the file in a single ``write`` call,
so a file cut off at any byte (a crash, a power loss) reads back up to its last whole record.

The data section starts with the first :meth:`ULogWriter.subscribe` or :meth:`ULogWriter.log`;
formats and parameters must come before it.

Example::

    with ULogWriter("flight.ulg") as log:
        log.add_format("vehicle_local_position", [("float", "x"), ("float", "y"), ("float", "z")])
        log.info("sys_name", "omniocta")
        log.param("MPC_XY_VEL_MAX", 12.0)
        pos = log.subscribe("vehicle_local_position")
        log.write(pos, 1_000, {"x": 0.0, "y": 1.0, "z": -2.0})
"""

from __future__ import annotations

import enum
import math
import os
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

HEADER_MAGIC = b"ULog\x01\x12\x35"
FILE_VERSION = 1
HEADER = struct.Struct("<7sBQ")  # magic, version, start timestamp (us)
RECORD_HEADER = struct.Struct("<HB")  # msg_size, msg_type
MAX_RECORD_PAYLOAD = 0xFFFF

FLAG_BITS = struct.Struct("<8B8B3Q")  # compat flags, incompat flags, appended offsets
ADD_LOGGED_HEAD = struct.Struct("<BH")  # multi_id, msg_id
DATA_HEAD = struct.Struct("<H")  # msg_id
LOGGING_HEAD = struct.Struct("<BQ")  # log level (ASCII '0'..'7'), timestamp (us)

TIMESTAMP_FIELD = "timestamp"
TIMESTAMP_TYPE = "uint64_t"
MAX_MULTI_ID = 0xFF
MAX_MSG_ID = 0xFFFF
MAX_KEY_LENGTH = 0xFF  # INFO / PARAMETER keys are prefixed by a uint8 length


class MsgType(enum.IntEnum):
    """ULog record types (the ASCII letter of each)."""

    FORMAT = ord("F")
    DATA = ord("D")
    INFO = ord("I")
    PARAMETER = ord("P")
    ADD_LOGGED_MSG = ord("A")
    LOGGING = ord("L")
    FLAG_BITS = ord("B")


class LogLevel(enum.IntEnum):
    """Log levels of LOGGING records, as in the Linux kernel (stored as ASCII '0'..'7')."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


# ULog type name -> struct code. "char" fields hold raw bytes (char[N] is a string).
FIELD_TYPES: dict[str, str] = {
    "int8_t": "b", "uint8_t": "B",
    "int16_t": "h", "uint16_t": "H",
    "int32_t": "i", "uint32_t": "I",
    "int64_t": "q", "uint64_t": "Q",
    "float": "f", "double": "d",
    "bool": "?", "char": "s",
}
FLOAT_TYPES = frozenset({"float", "double"})
# ULog type name -> numpy scalar type, little endian (for writing DATA records in blocks).
NUMPY_TYPES: dict[str, str] = {
    "int8_t": "i1", "uint8_t": "u1", "int16_t": "<i2", "uint16_t": "<u2",
    "int32_t": "<i4", "uint32_t": "<u4", "int64_t": "<i8", "uint64_t": "<u8",
    "float": "<f4", "double": "<f8", "bool": "?", "char": "S1",
}
# Short spellings accepted by add_format: "uint8" means "uint8_t", and so on.
TYPE_ALIASES: dict[str, str] = {
    name.removesuffix("_t"): name for name in FIELD_TYPES if name.endswith("_t")
}

TOPIC_NAME_RE = re.compile(r"[A-Za-z0-9_]+\Z")
FIELD_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
TYPE_RE = re.compile(r"(?P<base>[a-z0-9_]+)(?:\[(?P<size>[0-9]+)\])?\Z")


class ULogError(ValueError):
    """A value or call the ULog format cannot represent (bad name, type, value or order)."""


def _check_name(kind: str, name: str, pattern: re.Pattern[str]) -> str:
    if not isinstance(name, str) or not pattern.match(name):
        raise ULogError(f"illegal {kind} name {name!r}: must match {pattern.pattern[:-2]!r}")
    return name


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a format: ULog type name, array length (0 for a scalar) and name."""

    type_name: str
    array_size: int
    name: str

    @classmethod
    def parse(cls, type_str: str, name: str) -> Field:
        """Build a field from a type such as ``float``, ``uint8``, ``float[3]`` or ``char[16]``."""
        _check_name("field", name, FIELD_NAME_RE)
        match = TYPE_RE.match(type_str) if isinstance(type_str, str) else None
        base = match["base"] if match else None
        base = TYPE_ALIASES.get(base, base)
        if base not in FIELD_TYPES:
            raise ULogError(
                f"field {name!r}: unknown type {type_str!r} (known: {', '.join(FIELD_TYPES)},"
                " optionally as a fixed array such as float[3])")
        size = int(match["size"]) if match["size"] is not None else 0
        if match["size"] is not None and size < 1:
            raise ULogError(f"field {name!r}: array size must be at least 1, got {type_str!r}")
        if base == "char" and size == 0:
            size = 1
        return cls(base, size, name)

    @property
    def ulog_type(self) -> str:
        return f"{self.type_name}[{self.array_size}]" if self.array_size else self.type_name

    @property
    def struct_code(self) -> str:
        code = FIELD_TYPES[self.type_name]
        if self.type_name == "char":
            return f"{self.array_size}s"
        return f"{self.array_size}{code}" if self.array_size else code

    def flatten(self, value: object) -> list[object]:
        """The struct arguments for one value of this field, checked."""
        if self.type_name == "char":
            raw = value.encode("utf-8") if isinstance(value, str) else value
            if not isinstance(raw, (bytes, bytearray)):
                raise ULogError(f"field {self.name!r}: expected str or bytes, got {value!r}")
            if len(raw) > self.array_size:
                raise ULogError(
                    f"field {self.name!r}: {len(raw)} bytes do not fit in char[{self.array_size}]")
            return [bytes(raw)]
        if not self.array_size:
            return [self._scalar(value)]
        try:
            if isinstance(value, (str, bytes)):
                raise TypeError
            items = list(value)  # type: ignore[call-overload]  # a sequence or numpy array
        except TypeError:
            raise ULogError(
                f"field {self.name!r}: expected {self.array_size} values, got {value!r}") from None
        if len(items) != self.array_size:
            raise ULogError(
                f"field {self.name!r}: expected {self.array_size} values, got {len(items)}")
        return [self._scalar(item) for item in items]

    def _scalar(self, value: object) -> object:
        if self.type_name in FLOAT_TYPES:
            try:
                return float(value)  # type: ignore[arg-type]  # NaN and inf are allowed
            except (TypeError, ValueError):
                raise ULogError(f"field {self.name!r}: expected a number, got {value!r}") from None
        if isinstance(value, float) and not value.is_integer():
            raise ULogError(f"field {self.name!r} ({self.type_name}): {value!r} is not an integer")
        try:
            number = int(value)  # type: ignore[call-overload]
        except (TypeError, ValueError, OverflowError):
            raise ULogError(
                f"field {self.name!r} ({self.type_name}): expected an integer, got {value!r}"
            ) from None
        if self.type_name == "bool":
            if number not in (0, 1):
                raise ULogError(f"field {self.name!r} (bool): expected 0 or 1, got {value!r}")
            return bool(number)
        try:
            struct.pack("<" + FIELD_TYPES[self.type_name], number)
        except struct.error:
            raise ULogError(
                f"field {self.name!r}: {value!r} is out of range for {self.type_name}") from None
        return number


@dataclass(frozen=True, slots=True)
class Format:
    """A message format: its name, fields (timestamp first) and packed layout."""

    name: str
    fields: tuple[Field, ...]
    layout: struct.Struct

    @classmethod
    def build(cls, name: str, fields: Sequence[tuple[str, str]]) -> Format:
        _check_name("format", name, TOPIC_NAME_RE)
        parsed = [Field.parse(type_str, field_name) for type_str, field_name in fields]
        if not parsed or parsed[0].name != TIMESTAMP_FIELD:
            parsed.insert(0, Field(TIMESTAMP_TYPE, 0, TIMESTAMP_FIELD))
        if parsed[0].ulog_type != TIMESTAMP_TYPE:
            raise ULogError(f"format {name!r}: timestamp must be {TIMESTAMP_TYPE}")
        names = [field.name for field in parsed]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ULogError(f"format {name!r}: duplicate field names {duplicated}")
        layout = struct.Struct("<" + "".join(field.struct_code for field in parsed))
        return cls(name, tuple(parsed), layout)

    @property
    def value_fields(self) -> tuple[Field, ...]:
        """The fields a caller supplies (all but the leading timestamp)."""
        return self.fields[1:]

    def definition(self) -> bytes:
        """The FORMAT record payload: ``name:type field;type field;...``."""
        body = "".join(f"{field.ulog_type} {field.name};" for field in self.fields)
        return f"{self.name}:{body}".encode("ascii")

    def record_dtype(self) -> np.dtype:
        """numpy dtype of one whole DATA record of this format: record header, msg_id, fields.

        Packed (no padding), so that ``array.tobytes()`` of such records is what :meth:`pack`
        writes record by record; fill ``msg_size``, ``msg_type`` and ``msg_id`` with
        :meth:`ULogWriter.data_block`.
        """
        fields: list[tuple] = [("msg_size", "<u2"), ("msg_type", "u1"), ("msg_id", "<u2")]
        for field in self.fields:
            if field.type_name == "char":
                fields.append((field.name, f"S{field.array_size}"))
            elif field.array_size:
                fields.append((field.name, NUMPY_TYPES[field.type_name], (field.array_size,)))
            else:
                fields.append((field.name, NUMPY_TYPES[field.type_name]))
        dtype = np.dtype(fields)
        assert dtype.itemsize == RECORD_HEADER.size + DATA_HEAD.size + self.layout.size
        return dtype

    def pack(self, timestamp_us: int, values: Mapping[str, object] | Sequence[object]) -> bytes:
        fields = self.value_fields
        if isinstance(values, Mapping):
            missing = [f.name for f in fields if f.name not in values]
            unknown = sorted(set(values) - {f.name for f in fields})
            if missing or unknown:
                raise ULogError(
                    f"{self.name}: missing fields {missing}, unknown fields {unknown}")
            ordered = [values[f.name] for f in fields]
        else:
            ordered = list(values)
            if len(ordered) != len(fields):
                raise ULogError(
                    f"{self.name}: expected {len(fields)} values "
                    f"({', '.join(f.name for f in fields)}), got {len(ordered)}")
        args = self.fields[0].flatten(timestamp_us)
        for field, value in zip(fields, ordered):
            args.extend(field.flatten(value))
        return self.layout.pack(*args)


@dataclass(frozen=True, slots=True)
class Subscription:
    """An ADD_LOGGED_MSG: which format a msg_id carries, and its instance (multi_id)."""

    msg_id: int
    multi_id: int
    format: Format


def _typed_value(key: str, value: str | int | float) -> tuple[str, bytes]:
    """ULog type and encoding of an INFO / PARAMETER value."""
    if isinstance(value, str):
        raw = value.encode("utf-8")
        return f"char[{len(raw)}]", raw
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ULogError(f"{key!r}: value must be str, int or float, got {value!r}")
    if isinstance(value, float):
        return "float", struct.pack("<f", value)
    try:
        return "int32_t", struct.pack("<i", value)
    except struct.error:
        raise ULogError(f"{key!r}: integer {value} does not fit in int32_t") from None


class ULogWriter:
    """Writes a ULog file record by record (see the module docstring)."""

    def __init__(self, path_or_file: str | os.PathLike[str] | BinaryIO,
                 start_timestamp_us: int = 0) -> None:
        if isinstance(path_or_file, (str, os.PathLike)):
            self._file: BinaryIO = open(path_or_file, "wb")  # noqa: SIM115 - closed in close()
            self._owns_file = True
        else:
            self._file = path_or_file
            self._owns_file = False
        self._formats: dict[str, Format] = {}
        self._subscriptions: dict[int, Subscription] = {}
        self._in_data_section = False
        self._closed = False
        self.bytes_written = 0
        """Bytes written so far: the file offset just past the last whole record."""
        header = HEADER.pack(HEADER_MAGIC, FILE_VERSION, start_timestamp_us)
        self._write_raw(header)
        self._record(MsgType.FLAG_BITS, FLAG_BITS.pack(*([0] * 16), 0, 0, 0))

    # -- definitions section -------------------------------------------------------------------

    def add_format(self, name: str, fields: Sequence[tuple[str, str]]) -> Format:
        """Define a message format; ``fields`` are ``(type, name)`` pairs, timestamp implied."""
        self._require_definitions("add_format")
        if name in self._formats:
            raise ULogError(f"format {name!r} is already defined")
        fmt = Format.build(name, fields)
        self._record(MsgType.FORMAT, fmt.definition())
        self._formats[name] = fmt
        return fmt

    def info(self, key: str, value: str | int | float) -> None:
        """An INFO record, e.g. ``sys_name``, ``ver_sw``; str, int32 or float values."""
        self._record(MsgType.INFO, self._key_value(key, value))

    def param(self, name: str, value: int | float) -> None:
        """An initial parameter value: float or int32 (before the data section)."""
        self._require_definitions("param")
        if isinstance(value, str):
            raise ULogError(f"parameter {name!r}: value must be int or float, got {value!r}")
        self._record(MsgType.PARAMETER, self._key_value(name, value))

    # -- data section --------------------------------------------------------------------------

    def subscribe(self, name: str, multi_id: int = 0) -> int:
        """Start logging instance ``multi_id`` of format ``name``; returns its msg_id."""
        fmt = self._formats.get(name)
        if fmt is None:
            raise ULogError(f"unknown format {name!r}: call add_format first")
        if not 0 <= multi_id <= MAX_MULTI_ID:
            raise ULogError(f"multi_id must be in 0..{MAX_MULTI_ID}, got {multi_id}")
        if any(s.format is fmt and s.multi_id == multi_id for s in self._subscriptions.values()):
            raise ULogError(f"{name!r} instance {multi_id} is already subscribed")
        msg_id = len(self._subscriptions)
        if msg_id > MAX_MSG_ID:
            raise ULogError("too many subscriptions")
        self._in_data_section = True
        self._record(MsgType.ADD_LOGGED_MSG,
                     ADD_LOGGED_HEAD.pack(multi_id, msg_id) + name.encode("ascii"))
        self._subscriptions[msg_id] = Subscription(msg_id, multi_id, fmt)
        return msg_id

    def write(self, msg_id: int, timestamp_us: int,
              values: Mapping[str, object] | Sequence[object]) -> None:
        """One sample of a subscription: values by field name or in field order."""
        subscription = self._subscriptions.get(msg_id)
        if subscription is None:
            raise ULogError(f"unknown msg_id {msg_id}: call subscribe first")
        payload = subscription.format.pack(timestamp_us, values)
        self._record(MsgType.DATA, DATA_HEAD.pack(msg_id) + payload)

    def data_block(self, msg_id: int, count: int) -> np.ndarray:
        """``count`` DATA records of subscription ``msg_id`` as a numpy array to fill field by
        field (headers already set); write them with :meth:`write_block`. For high-rate topics:
        no per-value checks, so the caller owns the values (a float array cast to float32)."""
        subscription = self._subscriptions.get(msg_id)
        if subscription is None:
            raise ULogError(f"unknown msg_id {msg_id}: call subscribe first")
        dtype = subscription.format.record_dtype()
        block = np.zeros(count, dtype)
        block["msg_size"] = dtype.itemsize - RECORD_HEADER.size
        block["msg_type"] = MsgType.DATA
        block["msg_id"] = msg_id
        return block

    def write_block(self, records: bytes | bytearray | memoryview) -> None:
        """Whole records, already serialized (e.g. ``data_block(...)`` arrays, interleaved), in
        one ``write`` call. The caller guarantees they are whole DATA/LOGGING records."""
        if not self._in_data_section:
            raise ULogError("write_block needs the data section (subscribe first)")
        self._write_raw(records)

    def logging_record(self, level: LogLevel | int, text: str, timestamp_us: int) -> bytes:
        """The bytes of a LOGGING record (for :meth:`write_block`), checked as :meth:`log`."""
        head = LOGGING_HEAD.pack(ord("0") + LogLevel(level), self._timestamp(timestamp_us))
        payload = head + text.encode("utf-8")
        if len(payload) > MAX_RECORD_PAYLOAD:
            raise ULogError(f"LOGGING record of {len(payload)} bytes exceeds {MAX_RECORD_PAYLOAD}")
        return RECORD_HEADER.pack(len(payload), MsgType.LOGGING) + payload

    def log(self, level: LogLevel | int | str, text: str, timestamp_us: int) -> None:
        """A logged text message (PX4's mavlink_log / PX4_INFO output)."""
        if isinstance(level, str):
            try:
                level = LogLevel[level.upper()]
            except KeyError:
                raise ULogError(f"unknown log level {level!r}") from None
        level = LogLevel(level)
        self._in_data_section = True
        head = LOGGING_HEAD.pack(ord("0") + level, self._timestamp(timestamp_us))
        self._record(MsgType.LOGGING, head + text.encode("utf-8"))

    # -- file ----------------------------------------------------------------------------------

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._file.flush()
        if self._owns_file:
            self._file.close()

    def __enter__(self) -> ULogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------

    def _require_definitions(self, what: str) -> None:
        if self._in_data_section:
            raise ULogError(f"{what} must come before the data section "
                            "(the first subscribe or log call)")

    @staticmethod
    def _timestamp(timestamp_us: int) -> int:
        if isinstance(timestamp_us, float) and not math.isfinite(timestamp_us):
            raise ULogError(f"timestamp must be finite, got {timestamp_us!r}")
        value = int(timestamp_us)
        if not 0 <= value < 1 << 64:
            raise ULogError(f"timestamp {timestamp_us!r} is not a uint64 of microseconds")
        return value

    @staticmethod
    def _key_value(key: str, value: str | int | float) -> bytes:
        _check_name("key", key, FIELD_NAME_RE)
        type_name, raw = _typed_value(key, value)
        type_key = f"{type_name} {key}".encode("ascii")
        if len(type_key) > MAX_KEY_LENGTH:
            raise ULogError(f"key {key!r} is too long")
        return bytes([len(type_key)]) + type_key + raw

    def _record(self, msg_type: MsgType, payload: bytes) -> None:
        if len(payload) > MAX_RECORD_PAYLOAD:
            raise ULogError(f"{msg_type.name} record of {len(payload)} bytes exceeds "
                            f"{MAX_RECORD_PAYLOAD}")
        self._write_raw(RECORD_HEADER.pack(len(payload), msg_type) + payload)

    def _write_raw(self, data: bytes | bytearray | memoryview) -> None:
        if self._closed:
            raise ULogError("the log is closed")
        self._file.write(data)  # one call per record: a cut file ends at a record boundary
        self.bytes_written += len(data)


__all__ = [
    "FIELD_TYPES", "FILE_VERSION", "HEADER_MAGIC", "Field", "Format", "LogLevel", "MsgType",
    "Subscription", "ULogError", "ULogWriter",
]

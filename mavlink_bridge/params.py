"""Parameters over MAVLink's PARAM protocol, with PX4-style names of at most 16 characters.

Each parameter has a type (INT32 or REAL32), a default, bounds, a unit and an ``apply`` callback
that pushes a new value into the flight stack. Values travel bytewise-encoded: an INT32's four bytes
ride in PARAM_VALUE's float field (PARAM_ENCODE_BYTEWISE). Files use QGroundControl's .params format.
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import common as ML

from flightstack.params import ParamError, ParamType

MAV_PARAM_TYPE_INT32 = ML.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = ML.MAV_PARAM_TYPE_REAL32
# The declarations (flightstack.params, which imports no MAVLink) carry the same numbers.
assert (ParamType.INT32, ParamType.REAL32) == (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32)
#: PARAM_VALUE.param_id's length.
PARAM_ID_LEN = 16


@dataclass
class Param:
    name: str
    type: int                      # MAV_PARAM_TYPE_INT32 | MAV_PARAM_TYPE_REAL32
    value: float
    minimum: float
    maximum: float
    unit: str
    description: str
    apply: Callable[[float], None] | None = None


def encode_value(param_type: int, value: float) -> float:
    """The float that carries ``value`` in PARAM_VALUE/PARAM_SET (bytewise for integers)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(param_type: int, wire: float) -> float:
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class ParamTable:
    """Ordered parameters; thread-safe set/get."""

    def __init__(self) -> None:
        self._params: dict[str, Param] = {}
        self._lock = threading.Lock()

    def add(self, param: Param) -> None:
        if len(param.name) > PARAM_ID_LEN:
            raise ValueError(f"parameter name {param.name!r} is longer than {PARAM_ID_LEN} characters")
        self._params[param.name] = param

    def names(self) -> list[str]:
        return list(self._params)

    def __len__(self) -> int:
        return len(self._params)

    def get(self, name: str) -> Param:
        try:
            return self._params[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name}") from None

    def index(self, name: str) -> int:
        return self.names().index(name)

    def by_index(self, i: int) -> Param:
        names = self.names()
        if not 0 <= i < len(names):
            raise ParamError(f"no parameter with index {i}")
        return self._params[names[i]]

    def set(self, name: str, value: float) -> Param:
        """Validate and set; raises ParamError saying why (the value is then left unchanged)."""
        with self._lock:
            p = self.get(name)
            if not math.isfinite(value):
                raise ParamError(f"{name}: value must be finite")
            if p.type == MAV_PARAM_TYPE_INT32:
                if value != int(value):
                    raise ParamError(f"{name}: integer parameter, got {value}")
                value = float(int(value))
            if not p.minimum <= value <= p.maximum:
                raise ParamError(f"{name}: {value:g} outside [{p.minimum:g}, {p.maximum:g}] {p.unit}")
            if p.apply is not None:
                p.apply(value)
            p.value = value
            return p

    def save_qgc(self, path: str | Path, sysid: int = 1, compid: int = 1) -> None:
        lines = [f"# Onboard parameters for Vehicle {sysid}", "#",
                 "# Stack: omniocta-flightstack", "#", "# Vehicle-Id Component-Id Name Value Type"]
        for p in self._params.values():
            value = str(int(p.value)) if p.type == MAV_PARAM_TYPE_INT32 else repr(float(p.value))
            lines.append(f"{sysid}\t{compid}\t{p.name}\t{value}\t{p.type}")
        Path(path).write_text("\n".join(lines) + "\n")

    def load_qgc(self, path: str | Path) -> list[str]:
        """Set every parameter a QGC .params file names; returns the errors (unknown names, bad values)."""
        errors = []
        for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split("\t") if "\t" in line else line.split()
            if len(fields) < 4:
                errors.append(f"line {lineno}: expected 'sysid compid name value type'")
                continue
            name, value = fields[2], fields[3]
            try:
                self.set(name, float(value))
            except (ParamError, ValueError) as exc:
                errors.append(f"line {lineno}: {exc}")
        return errors

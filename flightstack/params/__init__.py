"""Every parameter a served vehicle has, declared once (PX4's module.yaml, in spirit): name, type,
default, range, unit, description, one module of declarations per part of the stack.

From these declarations come the served parameter table (``sitl.serve``, which binds each name to
what it sets), the defaults of the dataclasses that hold the values (``CommanderParams``,
``ShaperLimits``, ``ModelOptions``, ``PlannerSettings`` read :func:`default`), ``docs/parameters.md``
and the README's parameter section (``tools/gen_params.py``). A parameter whose default is vehicle
data (the controller gains) or the server's configuration has ``default = None`` and says where
its value comes from.

This package imports nothing of the flight stack, so that any module can read its defaults.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class ParamType(enum.IntEnum):
    """A parameter's type: MAVLink's MAV_PARAM_TYPE values, as PARAM_VALUE carries them."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamDecl:
    name: str                      # at most 16 characters (PARAM_VALUE.param_id)
    type: ParamType
    default: float | None          # None: from the vehicle file or the server's configuration
    minimum: float
    maximum: float
    unit: str
    description: str
    default_from: str = ""         # where a None default comes from

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than 16 characters")
        if self.default is not None and not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]")
        if self.default is None and not self.default_from:
            raise ValueError(f"{self.name}: a parameter without a default must say where it comes from")


def _collect() -> dict[str, tuple[str, ParamDecl]]:
    from flightstack.params import (commander, control, failure, gyro_filter, land_detector, planner, shaper, system,
                                   thrust_gain)
    table: dict[str, tuple[str, ParamDecl]] = {}
    for module in (control, gyro_filter, planner, commander, land_detector, shaper, system, failure, thrust_gain):
        group = module.__name__.rsplit(".", 1)[-1]
        for decl in module.PARAMS:
            if decl.name in table:
                raise ValueError(f"parameter {decl.name} declared twice")
            table[decl.name] = (group, decl)
    return table


#: name -> (group, declaration), in the served order.
_TABLE = _collect()
DECLARATIONS: tuple[ParamDecl, ...] = tuple(decl for _, decl in _TABLE.values())


def declaration(name: str) -> ParamDecl:
    return _TABLE[name][1]


def group_of(name: str) -> str:
    """The module that declares ``name`` (control, gyro_filter, planner, commander, land_detector, shaper, system,
    failure, thrust_gain)."""
    return _TABLE[name][0]


def default(name: str) -> float:
    """The declared default of ``name`` (for the dataclasses that hold the value)."""
    value = declaration(name).default
    if value is None:
        raise KeyError(f"{name} has no declared default: {declaration(name).default_from}")
    return value


__all__ = ["ParamType", "ParamDecl", "DECLARATIONS", "declaration", "default", "group_of"]

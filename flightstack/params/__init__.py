"""Every parameter a served vehicle has, declared once (PX4's module.yaml, in spirit): name, type,
default, range, unit, description, one module of declarations per part of the stack.

Each part that holds a parameter's value binds it (PX4's DEFINE_PARAMETERS): its ``param_bindings()``
returns a :class:`ParamBinding` per parameter, reading the value and setting it (the commander, the
controller, the failure monitor, the recovery, the thrust-gain estimator, the planner's settings).
From these come the served parameter table (``sitl.serve`` gathers the parts' bindings), the defaults of the dataclasses that hold the values (``CommanderParams``,
``ShaperLimits``, ``ModelOptions``, ``PlannerSettings`` read :func:`default`), ``docs/parameters.md``
and the README's parameter section (``tools/gen_params.py``). A parameter whose default is vehicle
data (the controller gains) or the server's configuration has ``default = None`` and says where
its value comes from.

This package imports nothing of the flight stack, so that any module can read its defaults.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable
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


class ParamError(ValueError):
    """A parameter value refused by the part it sets (one line saying why; the value is left unchanged)."""


@dataclass(frozen=True)
class ParamBinding:
    """What a declared parameter is in the part that holds it: ``get`` reads its value, ``set`` sets
    it (raising ParamError when the part refuses the value; None: read only). Set from the bridge
    thread: a part whose loop-side state must change at a tick boundary defers it itself."""

    name: str
    get: Callable[[], float]
    set: Callable[[float], None] | None = None


#: A settings field a parameter sets: (field name, the field's value from the parameter's).
SettingsField = tuple[str, Callable[[float], object]]


def settings_bindings(settings: Callable[[], object], fields: dict[str, SettingsField]) -> list[ParamBinding]:
    """Parameters that are fields of a settings dataclass (``settings()`` returns the live object)."""
    def binding(name: str, attr: str, convert: Callable[[float], object]) -> ParamBinding:
        return ParamBinding(name, lambda: float(getattr(settings(), attr)),
                            lambda value: setattr(settings(), attr, convert(value)))
    return [binding(name, attr, convert) for name, (attr, convert) in fields.items()]


def bind_all(bindings: Iterable[ParamBinding]) -> dict[str, ParamBinding]:
    """The bindings by name, in the declarations' order. RuntimeError naming every parameter declared
    but bound by no part, bound but not declared, or bound twice (a parameter added on one side only)."""
    by_name: dict[str, ParamBinding] = {}
    twice = []
    for binding in bindings:
        if binding.name in by_name:
            twice.append(binding.name)
        by_name[binding.name] = binding
    unbound = [d.name for d in DECLARATIONS if d.name not in by_name]
    undeclared = sorted(by_name.keys() - {d.name for d in DECLARATIONS})
    if unbound or undeclared or twice:
        raise RuntimeError(f"parameters declared but not bound: {unbound}; bound but not declared: {undeclared}; "
                           f"bound twice: {twice}")
    return {d.name: by_name[d.name] for d in DECLARATIONS}


__all__ = ["DECLARATIONS", "ParamBinding", "ParamDecl", "ParamError", "ParamType", "SettingsField", "bind_all",
           "declaration", "default", "group_of", "settings_bindings"]

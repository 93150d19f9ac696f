"""The allocators by name: one table used by ``sitl run --allocator``, ``sitl serve --allocator`` and
the CA_ALLOCATOR parameter (whose value is the index in this order: keep new ones at the end)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from flightstack.allocation.asym1 import OneStepActuationAllocator
from flightstack.allocation.base import ControlAllocation
from flightstack.allocation.mbno import MBNOAllocator
from flightstack.allocation.pinv import PseudoInverseAllocator
from flightstack.allocation.rateqp import RateQPAllocator
from flightstack.allocation.seqdesat import SequentialDesaturationAllocator

if TYPE_CHECKING:
    from flightstack.vehicle.params import VehicleParams


@dataclass(frozen=True)
class AllocatorSpec:
    name: str
    summary: str
    build: Callable[["VehicleParams", float], ControlAllocation]   # (vehicle, the planner's thrust margin [N])
    plans: bool = False          # the CiLQR planner supplies the nullspace reference X_ref


def _static(cls) -> Callable[["VehicleParams", float], ControlAllocation]:
    return lambda vehicle, planner_margin: cls(vehicle)


ALLOCATORS: dict[str, AllocatorSpec] = {spec.name: spec for spec in (
    AllocatorSpec("mbno", "MBNO: least-distance nullspace QP (paper eq. 14)", _static(MBNOAllocator)),
    AllocatorSpec("cilqr", "CiLQR planner + plan-tracking nullspace QP (the paper's method)",
                  lambda vehicle, planner_margin: MBNOAllocator(vehicle, planner_margin), plans=True),
    AllocatorSpec("pinv", "PX4 ControlAllocationPseudoInverse: pseudo-inverse, then clip", _static(PseudoInverseAllocator)),
    AllocatorSpec("seqdesat", "PX4 ControlAllocationSequentialDesaturation", _static(SequentialDesaturationAllocator)),
    AllocatorSpec("rateqp", "rate-penalized dynamic allocation (Harkegard 2004)", _static(RateQPAllocator)),
    AllocatorSpec("asym1", "one-step asymmetric-motor-aware nullspace choice", _static(OneStepActuationAllocator)),
)}

ALLOCATOR_NAMES: tuple[str, ...] = tuple(ALLOCATORS)


def allocator_spec(name: str) -> AllocatorSpec:
    """The spec of an allocator, or ValueError naming the choices."""
    try:
        return ALLOCATORS[name]
    except KeyError:
        raise ValueError(f"unknown allocator {name!r}; choose from {', '.join(ALLOCATOR_NAMES)}") from None

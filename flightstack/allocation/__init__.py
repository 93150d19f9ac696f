"""Control allocation, in PX4's control_allocator layout: the stage (``stage``: glue), the
effectiveness (``effectiveness``), one module per algorithm behind one interface (``base``), and the
registry of the selectable allocators (``registry``)."""

from .asym1 import OneStepActuationAllocator
from .base import Allocation, ControlAllocation, NonFiniteInputError
from .mbno import MBNOAllocator, NullspaceSolver
from .nullspace_qp import NullspaceQP, QPResult
from .pinv import PseudoInverseAllocator
from .rateqp import RateQPAllocator
from .registry import ALLOCATOR_NAMES, ALLOCATORS, AllocatorSpec, allocator_spec
from .seqdesat import SequentialDesaturationAllocator
from .wrench_fit import BoundedWrenchFit

__all__ = ["Allocation", "ControlAllocation", "NonFiniteInputError", "MBNOAllocator", "NullspaceSolver",
           "NullspaceQP", "QPResult", "PseudoInverseAllocator", "SequentialDesaturationAllocator",
           "RateQPAllocator", "OneStepActuationAllocator", "BoundedWrenchFit", "ALLOCATORS", "ALLOCATOR_NAMES",
           "AllocatorSpec", "allocator_spec"]

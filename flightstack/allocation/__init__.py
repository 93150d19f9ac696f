"""Allocation algorithms: the nullspace QP (MBNO and plan tracking) and the bounded wrench fit."""

from .mbno import Allocation, MBNOAllocator, NonFiniteInputError
from .nullspace_qp import NullspaceQP, QPResult
from .wrench_fit import BoundedWrenchFit

__all__ = ["Allocation", "MBNOAllocator", "NonFiniteInputError", "NullspaceQP", "QPResult",
           "BoundedWrenchFit"]

"""Poses the navigator and the missions share: a reference at rest, and the turns between attitudes."""

from __future__ import annotations

import numpy as np

from flightstack.messages import Reference
from flightstack.model.equations import so3_exp, so3_log


def rest(position: np.ndarray, attitude: np.ndarray) -> Reference:
    """A reference at rest at the pose (position ENU [m], attitude (3, 3))."""
    z = np.zeros(3)
    return Reference(np.array(position, float), z.copy(), z.copy(), np.array(attitude, float), z.copy(), z.copy())


def rotation_between(R_from: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """Rotation vector phi (body frame of R_from) with R_to = R_from Exp(phi), |phi| <= pi."""
    return so3_log(R_from.T @ R_to)


def level_attitude(yaw: float) -> np.ndarray:
    """The level attitude with heading ``yaw`` (ENU, from east towards north) [rad]."""
    return so3_exp(np.array([0.0, 0.0, yaw]))

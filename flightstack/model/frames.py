"""Frame conversions between the flight stack (world ENU, z up; body FLU) and MAVLink (NED, FRD).

ENU -> NED: (x, y, z) -> (y, x, -z). FLU -> FRD: (x, y, z) -> (x, -y, -z).
Attitudes: R_ned_frd = T_ned_enu R_enu_flu T_flu_frd with both T's the permutation/sign matrices
below. Quaternions are (w, x, y, z), Hamilton, as MAVLink sends them. This is the only module that
knows MAVLink's frames.
"""

from __future__ import annotations

import math

import numpy as np

ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])

#: PX4 SITL's default home (Zurich), used for GLOBAL_POSITION_INT and HOME_POSITION.
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6378137.0


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    return ENU_TO_NED @ np.asarray(v, float)


ned_to_enu = enu_to_ned       # the map is its own inverse


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    return FLU_TO_FRD @ np.asarray(v, float)


frd_to_flu = flu_to_frd


def attitude_to_ned(R_enu_flu: np.ndarray) -> np.ndarray:
    """Body FRD -> world NED rotation from the flight stack's body FLU -> world ENU rotation."""
    return ENU_TO_NED @ R_enu_flu @ FLU_TO_FRD


def attitude_from_ned(R_ned_frd: np.ndarray) -> np.ndarray:
    return ENU_TO_NED @ R_ned_frd @ FLU_TO_FRD


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) with w >= 0 (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z); it is normalized first. Raises on zero norm."""
    w, x, y, z = (float(c) for c in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not norm > 1e-9 or not math.isfinite(norm):
        raise ValueError(f"quaternion {tuple(q)} is not a rotation")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of R = Rz(yaw) Ry(pitch) Rx(roll), MAVLink's ATTITUDE convention."""
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def local_to_global(p_enu: np.ndarray) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt AMSL [m]) of a local ENU point, flat earth around home."""
    lat = HOME_LAT_DEG + math.degrees(p_enu[1] / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(p_enu[0] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon, HOME_ALT_M + float(p_enu[2])


def global_to_local(lat: float, lon: float, alt_rel: float) -> np.ndarray:
    """Local ENU point [m] of (lat, lon) [deg] and altitude above home [m]."""
    north = math.radians(lat - HOME_LAT_DEG) * EARTH_RADIUS_M
    east = math.radians(lon - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
    return np.array([east, north, alt_rel])


def level_attitude_from_ned_yaw(yaw_ned: float) -> np.ndarray:
    """Level body FLU -> world ENU attitude (3, 3) whose heading is a MAVLink (NED) yaw [rad].

    NED yaw is measured from north towards east; in ENU that is a rotation of pi/2 - yaw about up.
    Plain numpy (no numba), so the bridge thread never loads a compiled function mid-flight.
    """
    psi = math.pi / 2 - yaw_ned
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

"""Reference trajectories: 7th-order rest-to-rest full-pose segments (paper Sec. III-B and V).

A segment moves position p0 -> p1 and attitude R0 -> R0 Exp(phi) along the same profile
s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7, tau = (t - t0)/T, which starts and ends with
zero velocity, acceleration and jerk. A rotation vector phi, not an end attitude, defines the turn,
so that a full turn (|phi| = 2 pi, the paper's maneuver) is expressible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from flightstack.model.equations import so3_exp
from flightstack.jit import KERNEL
from flightstack.messages import Reference


@njit(**KERNEL)
def rest_to_rest_profile(tau: float, duration: float) -> tuple[float, float, float]:
    """s, ds/dt [1/s], d2s/dt2 [1/s^2] of the 7th-order profile at normalized time tau in [0, 1]."""
    tau = min(1.0, max(0.0, tau))
    t2, t3 = tau * tau, tau * tau * tau
    s = t2 * t2 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3) / duration
    dds = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3) / (duration * duration)
    return s, ds, dds


#: The profile's peak speed over its mean speed: ds/dt peaks at tau = 1/2, at 35/16 of 1/T. A leg of
#: length d flown in T peaks at 2.1875 d / T, so a speed limit v needs T >= 2.1875 d / v.
PROFILE_PEAK_TO_MEAN = 35.0 / 16.0


@njit(**KERNEL)
def segment_rows(times, t_start, duration, position_start, position_end, attitude_start, rotation, out):
    """Stage rows of one segment at times (T,) [s] into out (T, 24):
    [p (3), v (3), a (3), R (9, row-major), w (3), dw (3)]. Compiled and GIL-free: the planner
    thread evaluates 320 rows per window."""
    phi = np.empty(3)
    for i in range(times.shape[0]):
        s, ds, dds = rest_to_rest_profile((times[i] - t_start) / duration, duration)
        for j in range(3):
            delta = position_end[j] - position_start[j]
            out[i, j] = position_start[j] + s * delta
            out[i, 3 + j] = ds * delta
            out[i, 6 + j] = dds * delta
            # d/dt [R0 Exp(s phi)] = R0 Exp(s phi) hat(ds phi): body rate ds*phi (phi is its own axis).
            out[i, 18 + j] = ds * rotation[j]
            out[i, 21 + j] = dds * rotation[j]
            phi[j] = s * rotation[j]
        E = so3_exp(phi)
        for r in range(3):
            for c in range(3):
                out[i, 9 + 3 * r + c] = (attitude_start[r, 0] * E[0, c] + attitude_start[r, 1] * E[1, c]
                                         + attitude_start[r, 2] * E[2, c])


@dataclass(frozen=True)
class PoseSegment:
    """One rest-to-rest segment starting at t_start [s] and lasting duration [s]."""

    t_start: float
    duration: float
    position_start: np.ndarray    # (3,) m
    position_end: np.ndarray      # (3,) m
    attitude_start: np.ndarray    # (3, 3)
    rotation: np.ndarray          # (3,) rad, rotation vector in the start body frame

    def __post_init__(self) -> None:
        # Contiguous float64 copies: the compiled row kernel reads them, and a segment never
        # changes once made (previews on the planner thread rely on it).
        for name in ("position_start", "position_end", "attitude_start", "rotation"):
            object.__setattr__(self, name, np.array(getattr(self, name), dtype=float, order="C"))

    def sample(self, t: float) -> Reference:
        row = self.sample_rows(np.array([float(t)]))[0]
        return Reference(position=row[0:3], velocity=row[3:6], acceleration=row[6:9],
                         attitude=row[9:18].reshape(3, 3), angular_velocity=row[18:21],
                         angular_acceleration=row[21:24])

    def sample_rows(self, t: np.ndarray) -> np.ndarray:
        """Vectorized ``sample`` at times t (T,) [s] as stage rows (T, 24) (see ``segment_rows``)."""
        rows = np.empty((t.shape[0], 24))
        segment_rows(np.ascontiguousarray(t, dtype=float), self.t_start, self.duration, self.position_start,
                     self.position_end, self.attitude_start, self.rotation, rows)
        return rows

    @property
    def attitude_end(self) -> np.ndarray:
        return self.attitude_start @ so3_exp(self.rotation)


@dataclass
class PoseTrajectory:
    """A sequence of segments; before the first and after the last it holds the end pose at rest."""

    segments: list[PoseSegment] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return self.segments[-1].t_start + self.segments[-1].duration if self.segments else 0.0

    def sample(self, t: float) -> Reference:
        """Reference at time t [s]."""
        seg = self.segments[0]
        for candidate in self.segments:
            if t >= candidate.t_start:
                seg = candidate
        return seg.sample(t)

    def sample_rows(self, t: np.ndarray) -> np.ndarray:
        """Vectorized ``sample`` at times t (T,) [s] as stage rows (T, 24) (see PoseSegment)."""
        t = np.asarray(t, float)
        index = np.zeros(t.shape[0], dtype=int)
        for i, seg in enumerate(self.segments):
            index[t >= seg.t_start] = i
        rows = np.empty((t.shape[0], 24))
        for i, seg in enumerate(self.segments):
            mask = index == i
            if mask.any():
                rows[mask] = seg.sample_rows(t[mask])
        return rows

    @staticmethod
    def through(poses: list[tuple[np.ndarray, np.ndarray]], durations: list[float],
                attitude_start: np.ndarray | None = None, t_start: float = 0.0) -> "PoseTrajectory":
        """Chain rest-to-rest segments through (position (3,), rotation vector (3,)) waypoints.

        poses[0] is the start (its rotation vector is ignored); each later rotation vector is the
        turn from the previous waypoint, in that waypoint's body frame.
        """
        if len(durations) != len(poses) - 1:
            raise ValueError("need one duration per segment (len(poses) - 1)")
        R = np.eye(3) if attitude_start is None else np.asarray(attitude_start, float)
        t = t_start
        segments = []
        for (p0, _), (p1, phi), T in zip(poses[:-1], poses[1:], durations):
            if not T > 0:
                raise ValueError(f"segment duration must be > 0, got {T}")
            seg = PoseSegment(t, float(T), np.asarray(p0, float), np.asarray(p1, float), R,
                              np.asarray(phi, float))
            segments.append(seg)
            R = seg.attitude_end
            t += T
        return PoseTrajectory(segments)


def paper_trajectory() -> PoseTrajectory:
    """The paper's maneuver (Sec. V): (0, 0, 3) m -> (1, 1, 2) m in 60 s, one full turn about y."""
    return PoseTrajectory.through(
        [(np.array([0.0, 0.0, 3.0]), np.zeros(3)),
         (np.array([1.0, 1.0, 2.0]), np.array([0.0, 2.0 * math.pi, 0.0]))],
        durations=[60.0])

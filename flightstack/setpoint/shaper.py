"""Jerk-limited setpoint shaping (PX4's PositionSmoothing / trajectory generator, in spirit).

A setpoint from a ground station is a step. Tracked raw, it asks the controller for an impulse of
force and torque: the motors saturate, the wrench cannot be made, and a plan solved for the
reference of a moment ago is far from the new one. The shaper turns each step into a reference
that respects velocity, acceleration and jerk limits, and it is deterministic: the planner thread
predicts the very references the loop will track by running a copy of the shaper forward
(``ShaperPreview``).

Per axis, one tick is a cascade with a triple pole at -w (no overshoot in its linear zone):
v_des = sign(e) min(v_lim, v_brake(|e|), w/3 |e|), a_des = w (v_des - v) within the acceleration
limits, j = 3 w (a_des - a) within the jerk limit, with two guards that make the limits hold
exactly: the acceleration never passes its bound (j is cut to reach it at most), and the velocity
never passes its bound (jerk reverses when a |a| / 2 j_max of speed would still be gained).
v_brake(d) is the speed from which a jerk-limited stop takes distance d. Integration is exact for
the piecewise-constant jerk. Position axes are world x, y, z (z up, with separate up/down limits);
attitude is shaped as a rotation vector phi about an anchor attitude, R = R_anchor Exp(phi), the
anchor moving to the shaped attitude whenever the target attitude changes.

Each of the six axes (x, y, z, phi_x, phi_y, phi_z) has a mode (:class:`AxisMode`), as PX4's position
controller treats each axis of a trajectory setpoint by which of its fields are set:

* POSITION: track a target position that moves with its feed-forward velocity and acceleration
  (zero for a plain position setpoint): v_des = v_ff + the correction above, a_des = a_ff + w (v_des - v).
  A target moving smoothly within the limits is tracked with no lag, a step is shaped.
* VELOCITY: track a target velocity (moving with its feed-forward acceleration); the position
  integrates. This is how a velocity-only setpoint flies: the reference position moves along it, so
  the position loop tracks the velocity and keeps no error against it.
* ACCELERATION: track a target acceleration; velocity and position integrate (the velocity guard
  still holds the velocity limits).

The targets advance inside the step (p += v dt + a dt^2 / 2, v += a dt), so the preview extrapolates
a moving setpoint exactly as the loop will between two setpoints. With all three attitude axes in
VELOCITY mode (body rates), the anchor moves to the shaped attitude whenever |phi| passes
``REANCHOR_ANGLE``, inside the step too, so that phi stays small and the preview re-anchors alike.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from flightstack.model.equations import so3_exp, so3_log
from flightstack.jit import KERNEL, PLANNER_KERNEL
from flightstack.params import default
from flightstack.model.jacobians import so3_right_jacobian
from flightstack.messages import Reference

# Limits vector layout (``ShaperLimits.vector``).
L_VXY, L_VUP, L_VDN, L_AXY, L_AUP, L_ADN, L_JERK, L_WMAX, L_DWMAX, L_DDWMAX = range(10)
# Target layout (``SetpointShaper.targets``, (6, 3)): rows x, y, z, phi_x, phi_y, phi_z; columns:
T_POS, T_VEL, T_ACC = range(3)
#: |phi| [rad] past which a body-rate reference re-anchors (keeps phi far from the 2 pi singularity
#: of the rotation-vector chart, and J_r(phi) near I).
REANCHOR_ANGLE = 1.0


class AxisMode(enum.IntEnum):
    """What one shaper axis tracks (module docstring)."""

    POSITION = 0
    VELOCITY = 1
    ACCELERATION = 2


@dataclass(frozen=True)
class ShaperLimits:
    """Limits of the shaped reference, with PX4's parameter names where PX4 has one."""

    xy_vel_max: float = default("MPC_XY_VEL_MAX")        # m/s      MPC_XY_VEL_MAX (per horizontal axis here)
    z_vel_max_up: float = 0.5      # m/s      MPC_Z_VEL_MAX_UP
    z_vel_max_dn: float = default("MPC_Z_VEL_MAX_DN")      # m/s      MPC_Z_VEL_MAX_DN
    acc_hor_max: float = default("MPC_ACC_HOR_MAX")       # m/s^2    MPC_ACC_HOR_MAX
    acc_up_max: float = default("MPC_ACC_UP_MAX")        # m/s^2    MPC_ACC_UP_MAX
    acc_down_max: float = default("MPC_ACC_DOWN_MAX")      # m/s^2    MPC_ACC_DOWN_MAX
    jerk_max: float = default("MPC_JERK_MAX")          # m/s^3    MPC_JERK_MAX
    rate_max: float = default("SHP_ATT_RATE_MAX")          # rad/s    attitude rate per axis (this project's SHP_ATT_RATE_MAX)
    rate_acc_max: float = default("SHP_ATT_ACC_MAX")      # rad/s^2  SHP_ATT_ACC_MAX
    rate_jerk_max: float = default("SHP_ATT_JERK_MAX")     # rad/s^3  SHP_ATT_JERK_MAX

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"shaper limit {name} must be a finite number > 0, got {value!r}")

    def vector(self) -> np.ndarray:
        return np.array([self.xy_vel_max, self.z_vel_max_up, self.z_vel_max_dn, self.acc_hor_max, self.acc_up_max,
                         self.acc_down_max, self.jerk_max, self.rate_max, self.rate_acc_max, self.rate_jerk_max])


@njit(**KERNEL)
def braking_speed(distance: float, acc: float, jerk: float) -> float:
    """Speed [m/s] from which a stop with |a| <= acc and |j| <= jerk, starting at a = 0, takes
    ``distance``: v sqrt(v / j) below v = acc^2 / jerk, v^2 / 2a + v a / 2j above."""
    if distance <= 0.0:
        return 0.0
    if distance <= acc ** 3 / (jerk * jerk):
        return (distance * distance * jerk) ** (1.0 / 3.0)
    c = acc * acc / (2.0 * jerk)
    return -c + math.sqrt(c * c + 2.0 * acc * distance)


@njit(**KERNEL)
def axis_step(x, v, a, mode, target, v_pos, v_neg, a_pos, a_neg, j_max, dt):
    """One tick of the 1-D shaper; ``target`` (3,) is [p, v, a] of the target (advanced here by one
    tick, at constant acceleration), ``mode`` an AxisMode. Limits: v in [-v_neg, v_pos],
    a in [-a_neg, a_pos], |j| <= j_max. Returns (x, v, a, j) after the tick."""
    w = j_max / max(a_pos, a_neg)          # bandwidth of the cascade [1/s]
    tp, tv, ta = target[T_POS], target[T_VEL], target[T_ACC]
    if mode == AxisMode.ACCELERATION:
        a_des = min(a_pos, max(-a_neg, ta))
    else:
        v_des = tv
        if mode == AxisMode.POSITION:
            e = tp - x
            if e >= 0.0:
                v_des += min(v_pos, braking_speed(e, 0.5 * a_neg, 0.5 * j_max), w / 3.0 * e)
            else:
                v_des -= min(v_neg, braking_speed(-e, 0.5 * a_pos, 0.5 * j_max), -w / 3.0 * e)
        v_des = min(v_pos, max(-v_neg, v_des))
        a_des = min(a_pos, max(-a_neg, ta + w * (v_des - v)))
    j = min(j_max, max(-j_max, 3.0 * w * (a_des - a)))
    # Velocity guard: with a > 0, v still grows by a^2 / 2 j_max while a returns to zero at full
    # jerk. If that peak after this tick would pass the limit, reverse now: the peak from here is
    # then at most the limit (the previous tick checked exactly this state).
    a1 = a + j * dt
    v1 = v + a * dt + 0.5 * j * dt * dt
    if a1 > 0.0 and v1 + a1 * a1 / (2.0 * j_max) > v_pos:
        j = -j_max
    elif a1 < 0.0 and v1 - a1 * a1 / (2.0 * j_max) < -v_neg:
        j = j_max
    # Acceleration guard: reach the bound at most.
    j = min(j, (a_pos - a) / dt)
    j = max(j, (-a_neg - a) / dt)
    x_new = x + v * dt + 0.5 * a * dt * dt + j * dt * dt * dt / 6.0
    v_new = v + a * dt + 0.5 * j * dt * dt
    a_new = a + j * dt
    target[T_POS] = tp + tv * dt + 0.5 * ta * dt * dt
    target[T_VEL] = tv + ta * dt
    return x_new, v_new, a_new, j


@njit(**KERNEL)
def shaper_step(lin, ang, anchor, targets, modes, limits, dt):
    """Advance the shaper state by one tick in place. lin (3, 3): rows x, y, z; columns p, v, a.
    ang (3, 3): the same for phi about the anchor (3, 3). targets (6, 3), modes (6,): per axis
    (module docstring); both advance. Returns the jerks (6,) of the tick."""
    jerks = np.empty(6)
    for i in range(3):
        if i < 2:
            vp, vn, ap, an = limits[L_VXY], limits[L_VXY], limits[L_AXY], limits[L_AXY]
        else:
            vp, vn, ap, an = limits[L_VUP], limits[L_VDN], limits[L_AUP], limits[L_ADN]
        lin[i, 0], lin[i, 1], lin[i, 2], jerks[i] = axis_step(lin[i, 0], lin[i, 1], lin[i, 2], modes[i], targets[i],
                                                               vp, vn, ap, an, limits[L_JERK], dt)
        w, dw, ddw = limits[L_WMAX], limits[L_DWMAX], limits[L_DDWMAX]
        ang[i, 0], ang[i, 1], ang[i, 2], jerks[3 + i] = axis_step(ang[i, 0], ang[i, 1], ang[i, 2], modes[3 + i],
                                                                   targets[3 + i], w, w, dw, dw, ddw, dt)
    if (modes[3] == AxisMode.VELOCITY and modes[4] == AxisMode.VELOCITY and modes[5] == AxisMode.VELOCITY
            and ang[0, 0] ** 2 + ang[1, 0] ** 2 + ang[2, 0] ** 2 > REANCHOR_ANGLE ** 2):
        reanchor(lin, ang, anchor)
    return jerks


@njit(**KERNEL)
def reanchor(lin, ang, anchor):
    """Move the anchor to the shaped attitude in place: phi = 0, its rates the body rates."""
    row = np.empty(24)
    reference_row(lin, ang, anchor, row)
    for r in range(3):
        for c in range(3):
            anchor[r, c] = row[9 + 3 * r + c]
        ang[r, 0] = 0.0
        ang[r, 1] = row[18 + r]
        ang[r, 2] = row[21 + r]


@njit(**KERNEL)
def reference_row(lin, ang, anchor, out):
    """The shaped reference as a stage row (24,): [p, v, a, R (row-major), w, dw] (body rates)."""
    phi = np.empty(3)
    for i in range(3):
        out[i] = lin[i, 0]
        out[3 + i] = lin[i, 1]
        out[6 + i] = lin[i, 2]
        phi[i] = ang[i, 0]
    R = anchor @ so3_exp(phi)
    Jr = so3_right_jacobian(phi)
    for r in range(3):
        for c in range(3):
            out[9 + 3 * r + c] = R[r, c]
        # w = J_r(phi) phi_dot; dw ~= J_r(phi) phi_ddot (the dJ_r/dt phi_dot term is second order
        # in the small rates the limits allow, and only feeds the controller's feed-forward).
        out[18 + r] = Jr[r, 0] * ang[0, 1] + Jr[r, 1] * ang[1, 1] + Jr[r, 2] * ang[2, 1]
        out[21 + r] = Jr[r, 0] * ang[0, 2] + Jr[r, 1] * ang[1, 2] + Jr[r, 2] * ang[2, 2]


# The planner's horizon (0.2 ms for 320 rows, on its thread): releases the GIL (flightstack/jit.py).
@njit(**PLANNER_KERNEL)
def shaper_rows(lin, ang, anchor, targets, modes, limits, dt, count, out):
    """Rows of ``count`` ticks into out (count, 24), row 0 the current state, each next row one
    shaper tick later: what the loop will track if the setpoint stays. Works on copies."""
    lin = lin.copy()
    ang = ang.copy()
    anchor = anchor.copy()
    targets = targets.copy()
    for k in range(count):
        if k > 0:
            shaper_step(lin, ang, anchor, targets, modes, limits, dt)
        reference_row(lin, ang, anchor, out[k])


class SetpointShaper:
    """The shaper of one setpoint stream. ``reset`` to a reference, ``set_target`` (a pose) or
    ``set_linear`` / ``set_angular`` (per-axis modes), then ``step`` once per tick. Not thread-safe:
    its owner (the commander) holds its lock."""

    def __init__(self, dt: float, limits: ShaperLimits | None = None) -> None:
        self.dt = dt
        self.limits = limits or ShaperLimits()
        self._limits = self.limits.vector()
        self.lin = np.zeros((3, 3))
        self.ang = np.zeros((3, 3))
        self.anchor = np.eye(3)
        self.targets = np.zeros((6, 3))
        self.modes = np.zeros(6, dtype=np.int64)          # AxisMode per axis
        self.target_attitude: np.ndarray | None = np.eye(3)   # None: the attitude axes track rates
        self._row = np.empty(24)

    @property
    def target_position(self) -> np.ndarray:
        return self.targets[:3, T_POS].copy()

    def set_limits(self, limits: ShaperLimits) -> None:
        self.limits = limits
        self._limits = limits.vector()

    def reset(self, reference: Reference) -> None:
        """Start from a reference (the one tracked so far): its pose, rates and accelerations, held."""
        self.sync_linear(reference.position, reference.velocity, reference.acceleration)
        self.sync_angular(reference.attitude, reference.angular_velocity, reference.angular_acceleration)

    def sync_linear(self, position, velocity, acceleration, clip: bool = False) -> None:
        """Put the linear state at (p, v, a) and hold that position (a bumpless start). ``clip``:
        v and a clipped to the limits first (a vehicle flung by a wrench setpoint must not hand its
        speed on to the reference; a reference of our own is left as it is, with no jump)."""
        lim = self._limits
        if clip:
            velocity = np.clip(velocity, [-lim[L_VXY], -lim[L_VXY], -lim[L_VDN]], [lim[L_VXY], lim[L_VXY], lim[L_VUP]])
            acceleration = np.clip(acceleration, [-lim[L_AXY], -lim[L_AXY], -lim[L_ADN]],
                                   [lim[L_AXY], lim[L_AXY], lim[L_AUP]])
        self.lin[:, 0] = position
        self.lin[:, 1] = velocity
        self.lin[:, 2] = acceleration
        self.targets[:3] = 0.0
        self.targets[:3, T_POS] = self.lin[:, 0]
        self.modes[:3] = AxisMode.POSITION

    def sync_angular(self, attitude, angular_velocity, angular_acceleration, clip: bool = False) -> None:
        """Put the attitude state at (R, w, dw) and hold that attitude (a bumpless start); ``clip``
        as in ``sync_linear``."""
        lim = self._limits
        if clip:
            angular_velocity = np.clip(angular_velocity, -lim[L_WMAX], lim[L_WMAX])
            angular_acceleration = np.clip(angular_acceleration, -lim[L_DWMAX], lim[L_DWMAX])
        self.anchor = np.array(attitude, dtype=float)
        self.ang[:, 0] = 0.0
        self.ang[:, 1] = angular_velocity     # J_r(0) = I
        self.ang[:, 2] = angular_acceleration
        self.targets[3:] = 0.0
        self.modes[3:] = AxisMode.POSITION
        self.target_attitude = self.anchor.copy()

    def set_target(self, position: np.ndarray, attitude: np.ndarray) -> None:
        """A pose setpoint: position and attitude targets, at rest."""
        self.set_linear((AxisMode.POSITION,) * 3, position, np.zeros(3), np.zeros(3))
        self.set_angular(attitude, np.zeros(3))

    def set_linear(self, modes, position, velocity, acceleration) -> None:
        """Per world axis: its AxisMode and the target [p, v, a] (the fields the mode does not
        track are its feed-forward, or unused)."""
        self.modes[:3] = modes
        self.targets[:3, T_POS] = position
        self.targets[:3, T_VEL] = velocity
        self.targets[:3, T_ACC] = acceleration

    def set_angular(self, attitude: np.ndarray | None, rate: np.ndarray) -> None:
        """An attitude target (with ``rate`` (3,) its body-rate feed-forward [rad/s]), or None and
        ``rate`` the body rates to hold."""
        if attitude is None:
            if self.target_attitude is not None:
                self._reanchor()
            self.target_attitude = None
            self.modes[3:] = AxisMode.VELOCITY
            self.targets[3:] = 0.0
            self.targets[3:, T_VEL] = rate
            return
        attitude = np.asarray(attitude, dtype=float)
        if self.target_attitude is None or not np.array_equal(attitude, self.target_attitude):
            # Re-anchor at the shaped attitude, so that phi stays small and its target is the
            # shortest turn from where the reference is now.
            self._reanchor()
            self.target_attitude = attitude.copy()
        # The target restarts at the setpoint's attitude (it moves along ``rate`` until the next).
        self.targets[3:, T_POS] = so3_log(np.ascontiguousarray(self.anchor.T @ attitude))
        self.modes[3:] = AxisMode.POSITION
        self.targets[3:, T_VEL] = rate
        self.targets[3:, T_ACC] = 0.0

    def _reanchor(self) -> None:
        """Anchor at the shaped attitude; a held attitude target is re-expressed about it."""
        old_target = None if self.target_attitude is None else self.anchor @ so3_exp(self.targets[3:, T_POS].copy())
        reanchor(self.lin, self.ang, self.anchor)
        if old_target is not None:
            self.targets[3:, T_POS] = so3_log(np.ascontiguousarray(self.anchor.T @ old_target))

    def step(self) -> Reference:
        shaper_step(self.lin, self.ang, self.anchor, self.targets, self.modes, self._limits, self.dt)
        return self.current()

    def current(self) -> Reference:
        row = self._row
        reference_row(self.lin, self.ang, self.anchor, row)
        return Reference(row[0:3].copy(), row[3:6].copy(), row[6:9].copy(), row[9:18].reshape(3, 3).copy(),
                         row[18:21].copy(), row[21:24].copy())

    def preview(self) -> "ShaperPreview":
        """A snapshot for the planner thread (copies of the state and targets)."""
        return ShaperPreview(self.lin.copy(), self.ang.copy(), self.anchor.copy(), self.targets.copy(),
                             self.modes.copy(), self._limits.copy(), self.dt)


@dataclass(frozen=True)
class ShaperPreview:
    """The shaper's future output from a snapshot: ``rows(tick, count)``, row 0 the reference of the
    tick the snapshot was taken at (already computed), each next row one shaper tick later."""

    lin: np.ndarray
    ang: np.ndarray
    anchor: np.ndarray
    targets: np.ndarray
    modes: np.ndarray
    limits: np.ndarray
    dt: float

    def rows(self, tick: int, count: int) -> np.ndarray:
        out = np.empty((count, 24))
        shaper_rows(self.lin, self.ang, self.anchor, self.targets, self.modes, self.limits, self.dt, count, out)
        return out

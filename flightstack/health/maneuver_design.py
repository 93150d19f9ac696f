"""Designing the recovery maneuvers offline (``python -m sitl maneuvers``; ``maneuver.py`` flies them).

1. **The turn** (``solve_turn``): a direct multiple-shooting optimal control problem, solved by IPOPT
   through CasADi (``pip install '.[ocp]'``; an NLP of ~1300 variables is what both are made for).
   State: position, velocity (world), the body-to-world quaternion, body rate, and the working
   motors' actual thrusts; control: the thrusts' rates. The asymmetric first-order motor
   (tau_rise up, tau_fall down, command in [u_min, u_max]) bounds the rate exactly:

       (u_min - u) / tau_fall <= du/dt <= (u_max - u) / tau_rise

   (any rate in between is a command in bounds); the turn uses RATE_AUTHORITY of it, at both ends of
   each interval, and leaves the rest to the feedback. The rigid body is the plant's (m a = R A_f u - m g,
   J dw = A_tau u - w x J w); RK4 over each interval. Starting at the level hover's thrusts with the
   failed motors at zero, it minimizes the largest distance from the start, and ends hovering (v = 0,
   w = 0, thrust rates 0, the motors' wrench the weight's lift with no torque, every motor
   END_THRUST_MARGIN_N inside its bounds) within END_UP_TOLERANCE_DEG of the recovery attitude's up
   direction.
2. **The reference** (``sample``): the solution at the loop's ticks (linear in the state, the thrust
   rate held over each interval), and the command that makes the thrust rate on the loop's discrete
   motor (u + tau du, tau by the rate's sign).
3. **The gains** (``tvlqr_gains``): the loop's own discrete model (the plant's ``motor_step`` and
   ``rigid_body_step``), linearized along the reference by finite differences in the error state
   (``maneuver.error_state``), and the Riccati recursion backwards from the infinite-horizon LQR at
   the final hover.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from flightstack.health.maneuver import RecoveryManeuver, StoredManeuver, Turn, error_state, sample
from flightstack.model.equations import motor_step, rigid_body_step, so3_exp
from flightstack.model.frames import rotation_to_quaternion
from flightstack.vehicle.params import VehicleParams

#: the turn's length [s] and intervals (20 ms: the motors' fall time is in the thrust-rate bound, so
#: the interval need not resolve it); motor 3's turn settles in 0.6 s
TURN_DURATION_S = 1.0
TURN_INTERVALS = 50
#: the share of the motors' thrust rate the turn may use: the rest is left to the feedback (a command
#: at its bound can only be corrected one way, and a turn planned to the bound has no authority left)
RATE_AUTHORITY = 0.8
#: the end's up direction within this of the recovery attitude's [deg]: the turn may stop short of it
#: (the recovery's hold goes on from the end) where that leaves the motors the end margin
END_UP_TOLERANCE_DEG = 10.0
#: every working motor's thrust at the end at least this far from its bounds [N]: the hold's feedback
#: must be able to move each motor both ways (a motor resting at zero can only rise, slowly)
END_THRUST_MARGIN_N = 2.0
#: small costs that make the optimum unique: thrust rates [1/(N/s)^2] and body rates [1/(rad/s)^2]
THRUST_RATE_WEIGHT = 1e-4
BODY_RATE_WEIGHT = 1e-3
IPOPT_OPTIONS = {"max_iter": 3000, "print_level": 0, "tol": 1e-6, "sb": "yes"}
#: LQR weights on the error state: position [1/m^2], velocity, attitude [1/rad^2], body rate, thrust
#: [1/N^2], and on the command [1/N^2]. Position first: the target is the excursion
LQR_STATE_WEIGHTS = (400.0,) * 3 + (20.0,) * 3 + (200.0,) * 3 + (2.0,) * 3
LQR_THRUST_WEIGHT = 0.01
LQR_COMMAND_WEIGHT = 0.01
FINITE_DIFFERENCE_STEP = 1e-5
#: the gains are stored every this many ticks (10 ms) and held between: they change on the scale of the
#: motors' fall time (21 ms), and every tick's would make the file five times larger
GAIN_STRIDE = 5


@dataclass(frozen=True)
class StartState:
    """Where a turn starts, in the maneuver's frame: position, velocity (world), attitude, body rate,
    and every motor's thrust."""

    position: np.ndarray
    velocity: np.ndarray
    attitude: np.ndarray
    angular_velocity: np.ndarray
    thrust: np.ndarray

    def state(self, working: np.ndarray) -> np.ndarray:
        """The optimizer's state vector (13 + w,)."""
        return np.concatenate([self.position, self.velocity, rotation_to_quaternion(self.attitude),
                               self.angular_velocity, np.clip(self.thrust[working], 0.0, None)])


class DesignError(RuntimeError):
    """The optimizer found no turn (IPOPT's status says why), or CasADi is not installed."""


def require_casadi():
    try:
        import casadi
    except ImportError as exc:                      # the optional extra
        raise DesignError("designing maneuvers needs CasADi: pip install '.[ocp]'") from exc
    return casadi


def solve_turn(vehicle: VehicleParams, failed: tuple[int, ...], hover_thrust: np.ndarray, up_end: np.ndarray,
               duration: float = TURN_DURATION_S, intervals: int = TURN_INTERVALS,
               end_margin: float = END_THRUST_MARGIN_N, start: "StartState | None" = None) -> tuple[Turn, float]:
    """The turn of least excursion from level hover (or ``start``) to rest near the body's up direction
    ``up_end``, and IPOPT's time [s]."""
    ca = require_casadi()
    n = vehicle.rotor_count
    working = np.array([i for i in range(n) if i not in failed], dtype=int)
    A = np.asarray(vehicle.allocation_matrix)[:, working]
    J = ca.DM(np.asarray(vehicle.inertia))
    u_min, u_max = vehicle.thrust_min[working], vehicle.thrust_max[working]
    m, g = vehicle.mass, vehicle.gravity
    dt = duration / intervals
    w_count = len(working)

    def rotation(q):
        qw, qx, qy, qz = q[0], q[1], q[2], q[3]
        return ca.vertcat(
            ca.horzcat(1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)),
            ca.horzcat(2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)),
            ca.horzcat(2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)))

    def dynamics(x, du):
        v, q, w, u = x[3:6], x[6:10], x[10:13], x[13:]
        wrench = ca.mtimes(ca.DM(A), u)
        acceleration = ca.mtimes(rotation(q), wrench[0:3]) / m - ca.vertcat(0, 0, g)
        q_dot = 0.5 * ca.vertcat(-q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                                 q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                                 q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                                 q[0] * w[2] + q[1] * w[1] - q[2] * w[0])
        w_dot = ca.solve(J, wrench[3:6] - ca.cross(w, ca.mtimes(J, w)))
        return ca.vertcat(v, acceleration, q_dot, w_dot, du)

    opti = ca.Opti()
    X = opti.variable(13 + w_count, intervals + 1)
    U = opti.variable(w_count, intervals)
    excursion = opti.variable()
    x0 = (np.concatenate([np.zeros(6), [1.0, 0.0, 0.0, 0.0], np.zeros(3), hover_thrust[working]]) if start is None
          else start.state(working))
    opti.subject_to(X[:, 0] == x0)
    for k in range(intervals):
        x, du = X[:, k], U[:, k]
        k1 = dynamics(x, du)
        k2 = dynamics(x + dt / 2 * k1, du)
        k3 = dynamics(x + dt / 2 * k2, du)
        k4 = dynamics(x + dt * k3, du)
        opti.subject_to(X[:, k + 1] == x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        # at both ends of the interval: the thrust is linear over it and the bound linear in the
        # thrust, so it then holds all along (a fall planned from the start's bound alone would ask the
        # motor, near its end, for a rate below zero thrust's command)
        for u in (x[13:], X[13:, k + 1]):
            opti.subject_to(du >= RATE_AUTHORITY * (u_min - u) / vehicle.tau_fall)
            opti.subject_to(du <= RATE_AUTHORITY * (u_max - u) / vehicle.tau_rise)
    for k in range(intervals + 1):
        opti.subject_to(ca.sumsqr(X[0:3, k]) <= excursion ** 2)
        opti.subject_to(opti.bounded(u_min, X[13:, k], u_max))
    opti.subject_to(excursion >= 0)
    opti.subject_to(X[3:6, intervals] == 0)
    opti.subject_to(X[10:13, intervals] == 0)
    opti.subject_to(U[:, intervals - 1] == 0)
    opti.subject_to(opti.bounded(u_min + end_margin, X[13:, intervals], u_max - end_margin))
    up = ca.mtimes(rotation(X[6:10, intervals]).T, ca.DM([0.0, 0.0, 1.0]))
    end_wrench = ca.mtimes(ca.DM(A), X[13:, intervals])
    opti.subject_to(end_wrench[0:3] == m * g * up)          # hovering at the end: the weight's lift ...
    opti.subject_to(end_wrench[3:6] == 0)                   # ... and no torque
    opti.subject_to(ca.dot(up, ca.DM(np.asarray(up_end, float))) >= np.cos(np.radians(END_UP_TOLERANCE_DEG)))
    opti.minimize(excursion + THRUST_RATE_WEIGHT * ca.sumsqr(U) * dt / intervals
                  + BODY_RATE_WEIGHT * ca.sumsqr(X[10:13, :]) * dt)
    opti.set_initial(X, np.tile(x0[:, None], (1, intervals + 1)))
    opti.set_initial(excursion, 1.0)
    opti.solver("ipopt", {"print_time": False}, dict(IPOPT_OPTIONS))
    began = time.perf_counter()
    try:
        solution = opti.solve()
    except RuntimeError as exc:
        raise DesignError(f"motors {[i + 1 for i in failed]} off: IPOPT found no turn "
                          f"({opti.stats().get('return_status', exc)})") from exc
    state = np.asarray(solution.value(X))
    return (Turn(tuple(failed), working, dt, state, np.asarray(solution.value(U)).reshape(w_count, intervals)),
            time.perf_counter() - began)


def _step(vehicle: VehicleParams, p, v, R, w, u, command, alphas):
    """The loop's model of one tick: the motors, then the rigid body under their wrench (the plant's order)."""
    J = np.asarray(vehicle.inertia)
    u_next = motor_step(u, command, *alphas)
    p, v, R, w = rigid_body_step(p, v, R, w, vehicle.allocation_matrix @ u_next, vehicle.mass, J,
                                 np.linalg.inv(J), vehicle.gravity, vehicle.dt, 1)
    return p, v, R, w, u_next


def linearize(vehicle: VehicleParams, maneuver: RecoveryManeuver, j: int) -> tuple[np.ndarray, np.ndarray]:
    """(A_j, B_j): e_{j+1} = A_j e_j + B_j (command correction), finite differences of ``_step``."""
    alphas = vehicle.motor_alphas()
    m, work = maneuver, maneuver.working
    size = 12 + len(work)
    p, v, R, w, u = m.position[j], m.velocity[j], m.attitude[j], m.angular_velocity[j], m.thrust[j]
    c = m.command[j]
    h = FINITE_DIFFERENCE_STEP
    base = error_state(m, j + 1, *_step(vehicle, p, v, R, w, u, c, alphas))
    A = np.empty((size, size))
    for i in range(size):
        d = np.zeros(size)
        d[i] = h
        u_i = u.copy()
        u_i[work] += d[12:]
        after = _step(vehicle, p + d[0:3], v + d[3:6], R @ so3_exp(d[6:9]), w + d[9:12], u_i, c, alphas)
        A[:, i] = (error_state(m, j + 1, *after) - base) / h
    B = np.empty((size, len(work)))
    for i, motor in enumerate(work):
        # one-sided, away from the nearer bound: a command at u_max can only fall
        step = -h if c[motor] >= vehicle.thrust_max[motor] else h
        c_i = c.copy()
        c_i[motor] += step
        B[:, i] = (error_state(m, j + 1, *_step(vehicle, p, v, R, w, u, c_i, alphas)) - base) / step
    return A, B


def tvlqr_gains(vehicle: VehicleParams, maneuver: RecoveryManeuver) -> np.ndarray:
    """(ticks, w, 12 + w): the time-varying LQR gains along the maneuver (``LQR_*`` weights)."""
    w_count = len(maneuver.working)
    Q = np.diag(list(LQR_STATE_WEIGHTS) + [LQR_THRUST_WEIGHT] * w_count)
    R = LQR_COMMAND_WEIGHT * np.eye(w_count)
    models = [linearize(vehicle, maneuver, j) for j in range(maneuver.ticks)]
    P = solve_discrete_are(*models[-1], Q, R)          # the final hover, held
    gains = np.empty((maneuver.ticks, w_count, 12 + w_count))
    for j in reversed(range(maneuver.ticks)):
        A, B = models[j]
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        P = 0.5 * (P + P.T)
        gains[j] = K
    return gains


def design(vehicle: VehicleParams, failed: tuple[int, ...], hover_thrust: np.ndarray,
           up_end: np.ndarray, start: StartState | None = None) -> tuple[StoredManeuver, float]:
    """The whole design of one failure set's maneuver (turn, reference, gains every GAIN_STRIDE ticks)
    and IPOPT's time [s]. Where no turn ends with END_THRUST_MARGIN_N, one that ends with none."""
    try:
        turn, seconds = solve_turn(vehicle, failed, hover_thrust, up_end, start=start)
    except DesignError:
        # some pairs' hover near the recovery attitude has a motor within the margin of a bound
        turn, seconds = solve_turn(vehicle, failed, hover_thrust, up_end, end_margin=0.0, start=start)
    gains = tvlqr_gains(vehicle, sample(vehicle, turn))
    return StoredManeuver(turn, gains[::GAIN_STRIDE].copy(), GAIN_STRIDE), seconds

"""Per-tick flight log, preallocated and written as a compressed ``.npz``.

Format (``log.npz``), one row per tick k, time t = k * dt; n rotors, k_ns = n - 6:

=================  ===========  =====  ===================================================
key                shape        unit   meaning
=================  ===========  =====  ===================================================
t                  (T,)         s      tick time
position           (T, 3)       m      p, world (z up), at the start of the tick
velocity           (T, 3)       m/s    v, world
attitude           (T, 3, 3)    -      R, body -> world
angular_velocity   (T, 3)       rad/s  w, body
ref_position       (T, 3)       m      p_r
ref_velocity       (T, 3)       m/s    v_r
ref_attitude       (T, 3, 3)    -      R_r
ref_angular_vel    (T, 3)       rad/s  w_r, reference body frame
wrench_request     (T, 6)       N, Nm  [R^T f_w*; tau_b*], the controller's requested body wrench
u_cmd              (T, n)       N      commanded thrusts
u_act              (T, n)       N      motor thrusts after this tick's motor step (plant truth)
nullspace_x        (T, k_ns)    -      X with u_cmd = u0 + N X
alloc_status       (T,)         -      flightstack.messages.AllocationStatus
alloc_source       (T,)         -      flightstack.messages.AllocationSource (0 MBNO, 1 plan)
plan_window        (T,)         -      id of the planner window whose plan ran the tick (-1: none)
unallocated        (T, 6)       N, Nm  w - A u_cmd, the wrench requested but not made (docs/allocators.md)
tick_compute_s     (T,)         s      wall time of the flight-stack tick (not the plant)
=================  ===========  =====  ===================================================

With the motor-gain estimator on (``thrust_gain=True``, docs/thrust_estimation.md):

=================  ===========  =====  ===================================================
thrust_gain        (T, n)       -      delta_hat, each motor's relative thrust gain (zero mean)
thrust_gain_std    (T, n)       -      its standard deviation
thrust_gain_alloc  (T, n)       -      the gain the allocators used at the tick, minus 1
=================  ===========  =====  ===================================================

With the EKF (``estimation=True``) position ... angular_velocity are the plant's truth at the
tick, and these keys hold the estimate (what the flight stack used) and the IMU's biases:

=================  ===========  =====  ===================================================
est_position       (T, 3)       m      estimated p
est_velocity       (T, 3)       m/s    estimated v
est_attitude       (T, 3, 3)    -      estimated R
est_gyro_bias      (T, 3)       rad/s  estimated gyro bias;   true_gyro_bias: the IMU's
est_accel_bias     (T, 3)       m/s^2  estimated accel bias;  true_accel_bias: the IMU's
=================  ===========  =====  ===================================================
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightstack.runtime import TickOutput


class TickLog:
    """Preallocated arrays for ``ticks`` rows; ``record`` fills row i."""

    def __init__(self, ticks: int, rotors: int, nullspace_dim: int, dt: float, estimation: bool = False,
                 thrust_gain: bool = False) -> None:
        self.dt = dt
        self.rows = 0
        T = ticks
        self.data: dict[str, np.ndarray] = {
            "t": np.zeros(T), "position": np.zeros((T, 3)), "velocity": np.zeros((T, 3)),
            "attitude": np.zeros((T, 3, 3)), "angular_velocity": np.zeros((T, 3)),
            "ref_position": np.zeros((T, 3)), "ref_velocity": np.zeros((T, 3)),
            "ref_attitude": np.zeros((T, 3, 3)), "ref_angular_vel": np.zeros((T, 3)),
            "wrench_request": np.zeros((T, 6)), "u_cmd": np.zeros((T, rotors)),
            "u_act": np.zeros((T, rotors)), "nullspace_x": np.zeros((T, nullspace_dim)),
            "alloc_status": np.zeros(T, dtype=np.int8), "alloc_source": np.zeros(T, dtype=np.int8),
            "plan_window": np.full(T, -1, dtype=np.int32), "unallocated": np.zeros((T, 6)),
            "tick_compute_s": np.zeros(T),
        }
        if estimation:
            for key, shape in (("est_position", (3,)), ("est_velocity", (3,)), ("est_attitude", (3, 3)),
                               ("est_gyro_bias", (3,)), ("est_accel_bias", (3,)), ("true_gyro_bias", (3,)),
                               ("true_accel_bias", (3,))):
                self.data[key] = np.zeros((T, *shape))
        if thrust_gain:
            for key in ("thrust_gain", "thrust_gain_std", "thrust_gain_alloc"):
                self.data[key] = np.zeros((T, rotors))

    def record(self, out: TickOutput, motor_thrust: np.ndarray, compute_s: float, plan_window: int = -1,
               truth=None) -> None:
        """truth: the plant's state at the tick (a PlantState), when the estimate is not the truth."""
        i, d = self.rows, self.data
        est, ref, cmd = out.estimate, out.reference, out.command
        d["t"][i] = est.tick * self.dt
        state = est if truth is None else truth
        d["position"][i] = state.position
        d["velocity"][i] = state.velocity
        d["attitude"][i] = state.attitude
        d["angular_velocity"][i] = state.angular_velocity
        if truth is not None and "est_position" in d:
            d["est_position"][i] = est.position
            d["est_velocity"][i] = est.velocity
            d["est_attitude"][i] = est.attitude
        d["ref_position"][i] = ref.position
        d["ref_velocity"][i] = ref.velocity
        d["ref_attitude"][i] = ref.attitude
        d["ref_angular_vel"][i] = ref.angular_velocity
        d["wrench_request"][i] = out.wrench.wrench_body
        d["u_cmd"][i] = cmd.thrust
        d["u_act"][i] = motor_thrust
        d["nullspace_x"][i] = cmd.nullspace_coordinates
        d["alloc_status"][i] = int(cmd.status)
        d["alloc_source"][i] = int(cmd.source)
        d["plan_window"][i] = plan_window
        d["unallocated"][i] = cmd.unallocated_wrench
        d["tick_compute_s"][i] = compute_s
        gains = out.thrust_gain
        if gains is not None and "thrust_gain" in d:
            d["thrust_gain"][i] = gains.delta
            d["thrust_gain_std"][i] = gains.std
            d["thrust_gain_alloc"][i] = gains.allocated_gain - 1.0
        self.rows += 1

    def record_biases(self, ekf_state: np.ndarray, suite) -> None:
        """The estimated (EKF state (16,)) and true (SensorSuite) IMU biases of the row just recorded."""
        i, d = self.rows - 1, self.data
        d["est_gyro_bias"][i] = ekf_state[10:13]
        d["est_accel_bias"][i] = ekf_state[13:16]
        d["true_gyro_bias"][i] = suite.gyro_bias
        d["true_accel_bias"][i] = suite.accel_bias

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded rows (a view per key)."""
        return {k: v[: self.rows] for k, v in self.data.items()}

def save_log(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a log (the arrays of ``TickLog.arrays``) as a compressed .npz."""
    np.savez_compressed(path, **arrays)


def load_log(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}

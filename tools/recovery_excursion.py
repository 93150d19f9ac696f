#!/usr/bin/env python3
"""The least position excursion a recovery turn allows, per failure (docs/failures.md).

    python tools/recovery_excursion.py [--motors 1 2 ...] [--pair 2,3 ...]

After a failure that makes level hover infeasible the vehicle must turn to its recovery attitude
(``flightstack.health.recovery``), and on the way it cannot make the weight's lift with no horizontal
force. This tool computes, for the attitude chosen from level and the shaper's turn to it
(SHP_ATT_RATE_MAX, SHP_ATT_ACC_MAX, SHP_ATT_JERK_MAX; the reference the loop is given):

* at each attitude on the turn, f_min: the smallest horizontal force (2-norm) of any thrusts in
  bounds that make the weight's lift, (a) with zero torque, (b) with any torque (a QP each, piqp);
* the turn's duration T and the horizontal impulse it cannot avoid, J = integral of f_min dt;
* the excursion of an ideal vehicle that turns exactly on the shaped profile, is pushed by f_min
  along one direction the whole turn (the most a position loop cannot cancel) and then brakes with
  the target's force margin: x = integral of v dt over the turn + v_T^2 / (2 margin / m).

It ignores the motors' rise time (0.15 s: the remaining motors cannot take over at once) and, in
(a), the torque the turn itself needs, so it is optimistic: a lower estimate of the excursion of
this turn, not of every possible manoeuvre (a faster turn costs less impulse). (b) is a lower
bound on the force at each attitude whatever the torque.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import piqp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.model.equations import so3_log  # noqa: E402
from flightstack.messages import Reference  # noqa: E402
from flightstack.health.recovery import RecoveryAttitudes, nearest_with_up  # noqa: E402
from flightstack.setpoint.shaper import SetpointShaper  # noqa: E402
from flightstack.vehicle.params import VehicleParams, load_vehicle  # noqa: E402


def least_horizontal_force(v: VehicleParams, failed: tuple[int, ...], up: np.ndarray, zero_torque: bool) -> float:
    """min |(I - d d^T) A_f u| over thrusts in bounds with d^T A_f u = m g (and A_tau u = 0) [N]."""
    A = v.allocation_matrix
    lo, hi = np.array(v.thrust_min, float), np.array(v.thrust_max, float)
    lo[list(failed)] = hi[list(failed)] = 0.0
    across = (np.eye(3) - np.outer(up, up)) @ A[:3]
    P = across.T @ across + 1e-9 * np.eye(A.shape[1])
    rows = [up @ A[:3]] + (list(A[3:]) if zero_torque else [])
    rhs = [v.mass * v.gravity] + ([0.0, 0.0, 0.0] if zero_torque else [])
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    solver.settings.max_iter = 200
    solver.setup(np.asfortranarray(P), np.zeros(A.shape[1]), np.asfortranarray(np.array(rows)), np.array(rhs),
                 None, None, None, lo, hi)
    if solver.solve() != piqp.PIQP_SOLVED:
        return float("nan")                                  # the lift itself is out of reach
    return float(np.linalg.norm(across @ np.array(solver.result.x)))


def shaped_turn(v: VehicleParams, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times (K,) [s] and up directions (K, 3) of the shaper's turn from level to ``target``."""
    shaper = SetpointShaper(v.dt)
    z = np.zeros(3)
    shaper.reset(Reference(z.copy(), z.copy(), z.copy(), np.eye(3), z.copy(), z.copy()))
    shaper.set_angular(target, np.zeros(3))
    times, ups = [0.0], [np.array([0.0, 0.0, 1.0])]
    for k in range(1, 20000):
        ref = shaper.step()
        times.append(k * v.dt)
        ups.append(ref.attitude[2].copy())
        if np.linalg.norm(so3_log(np.ascontiguousarray(target.T @ ref.attitude))) < 1e-3:
            break
    return np.array(times), np.array(ups)


def excursion(v: VehicleParams, failed: tuple[int, ...], attitudes: RecoveryAttitudes, every: int = 10) -> dict:
    choice = attitudes.choose(failed, np.eye(3))
    target = nearest_with_up(np.eye(3), choice.up_body)
    t, ups = shaped_turn(v, target)
    out = {"failed": [i + 1 for i in failed], "target_roll_pitch_deg": (choice.roll_deg, choice.pitch_deg),
           "turn_deg": float(np.degrees(np.arccos(np.clip(choice.up_body[2], -1, 1)))), "turn_s": float(t[-1]),
           "force_margin_N": choice.force_margin}
    idx = np.arange(0, len(t), every)
    for key, zero_torque in (("zero_torque", True), ("any_torque", False)):
        f = np.array([least_horizontal_force(v, failed, ups[i], zero_torque) for i in idx])
        unreachable = float(np.mean(np.isnan(f)))           # lift and zero torque out of reach there
        f = np.nan_to_num(f, nan=0.0)                        # counted as no force: more optimistic still
        ts = t[idx]
        acc = f / v.mass
        vel = np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * np.diff(ts))])
        x_turn = float(np.sum(0.5 * (vel[1:] + vel[:-1]) * np.diff(ts)))
        margin = choice.force_margin or 0.0
        braking = float(vel[-1] ** 2 / (2 * margin / v.mass)) if margin > 0 else float("inf")
        out[key] = {"unreachable_share": unreachable, "f_min_level_N": float(f[0]) if unreachable < 1 else None, "impulse_Ns": float(vel[-1] * v.mass), "v_end_mps": float(vel[-1]),
                    "x_turn_m": x_turn, "x_brake_m": braking, "excursion_m": x_turn + braking}
    return out


def f0(v: VehicleParams, r: dict) -> float:
    """The zero-torque least horizontal force at level (NaN: the lift with zero torque is out of reach)."""
    return least_horizontal_force(v, tuple(i - 1 for i in r["failed"]), np.array([0.0, 0.0, 1.0]), True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--motors", type=int, nargs="*", default=list(range(1, 9)))
    args = parser.parse_args(argv)
    v = load_vehicle()
    attitudes = RecoveryAttitudes(v)
    print("| motor | target (roll, pitch) [deg] | turn [deg] / [s] | force margin [N] | f_min level, zero / any torque [N] "
          "| turn with lift + zero torque out of reach [%] | impulse [N s] | least excursion, zero torque [m] (turn + braking) "
          "| with any torque [m] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for motor in args.motors:
        r = excursion(v, (motor - 1,), attitudes)
        z, a = r["zero_torque"], r["any_torque"]
        print(f"| {motor} | ({r['target_roll_pitch_deg'][0]:.0f}, {r['target_roll_pitch_deg'][1]:.0f}) | "
              f"{r['turn_deg']:.0f} / {r['turn_s']:.2f} | {r['force_margin_N']:.1f} | "
              f"{'-' if z['f_min_level_N'] is None or np.isnan(f0(v, r)) else format(z['f_min_level_N'], '.1f')} / "
              f"{a['f_min_level_N']:.1f} | {100 * z['unreachable_share']:.0f} | {z['impulse_Ns']:.2f} | {z['excursion_m']:.2f} "
              f"({z['x_turn_m']:.2f} + {z['x_brake_m']:.2f}) | {a['excursion_m']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

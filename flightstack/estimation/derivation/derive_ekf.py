"""Derive the error-state EKF's Jacobians with SymForce and generate their code (as PX4's EKF2 does).

Run from the repository root (SymForce is a dev extra, not needed at runtime):

    python -m flightstack.estimation.derivation.derive_ekf

The generated modules land in flightstack/estimation/generated/ (committed) as numba-compiled
Python. Conventions (flightstack/model/equations.py): world z up, gravity along -z; q = (w, x, y, z)
maps body to world; the attitude error is a body-frame right perturbation, R = R_hat Exp(dtheta).
Error state dx = [dp, dv, dtheta, dbg, dba] (15); IMU noise n = [n_gyro, n_accel] (6).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import symforce

symforce.set_epsilon_to_symbol()

import symforce.symbolic as sf  # noqa: E402
from symforce import codegen  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "generated"


def _rot(q: sf.V4) -> sf.Rot3:
    return sf.Rot3(sf.Quaternion(xyz=sf.V3(q[1], q[2], q[3]), w=q[0]))


def _propagate(p, v, R, bg, ba, gyro, accel, n_g, n_a, dt, gravity, epsilon):
    """One IMU step: the nominal propagation with noise (the same equations as ekf.predict_nominal)."""
    w = gyro - bg - n_g
    f = accel - ba - n_a
    a = R * f - sf.V3(0, 0, gravity)
    p_next = p + v * dt + a * (dt * dt / 2)
    v_next = v + a * dt
    R_next = R * sf.Rot3.from_tangent(w * dt, epsilon=epsilon)
    return p_next, v_next, R_next, bg, ba


def imu_step_jacobians(p: sf.V3, v: sf.V3, q: sf.V4, bg: sf.V3, ba: sf.V3, gyro: sf.V3, accel: sf.V3,
                       dt: sf.Scalar, gravity: sf.Scalar, epsilon: sf.Scalar):
    """F = d dx+/d dx (15x15) and G = d dx+/d n (15x6) of one IMU step, at dx = 0, n = 0."""
    dx = sf.M(15, 1, sf.symbols("dx:15"))
    n = sf.M(6, 1, sf.symbols("n:6"))
    R = _rot(q)
    dp, dv, dth, dbg, dba = (sf.V3(dx[3 * i:3 * i + 3]) for i in range(5))
    n_g, n_a = sf.V3(n[0:3]), sf.V3(n[3:6])
    true_next = _propagate(p + dp, v + dv, R * sf.Rot3.from_tangent(dth, epsilon=epsilon), bg + dbg, ba + dba,
                           gyro, accel, n_g, n_a, dt, gravity, epsilon)
    zero3 = sf.V3.zero()
    nom_next = _propagate(p, v, R, bg, ba, gyro, accel, zero3, zero3, dt, gravity, epsilon)
    err = sf.M(15, 1, list(true_next[0] - nom_next[0]) + list(true_next[1] - nom_next[1])
               + list(nom_next[2].local_coordinates(true_next[2], epsilon=epsilon))
               + list(true_next[3] - nom_next[3]) + list(true_next[4] - nom_next[4]))
    at_zero = {s: 0 for s in list(dx) + list(n)}
    F = err.jacobian(dx).subs(at_zero)
    G = err.jacobian(n).subs(at_zero)
    return F, G


def position_observation(p: sf.V3, q: sf.V4, lever_arm: sf.V3, epsilon: sf.Scalar):
    """h = p + R r (an antenna or marker at r in body) and H = dh/d dx (3x15)."""
    dx = sf.M(15, 1, sf.symbols("dx:15"))
    R = _rot(q) * sf.Rot3.from_tangent(sf.V3(dx[6:9]), epsilon=epsilon)
    h_true = p + sf.V3(dx[0:3]) + R * lever_arm
    h = p + _rot(q) * lever_arm
    H = h_true.jacobian(dx).subs({s: 0 for s in dx})
    return h, H


def attitude_observation(q: sf.V4, q_meas: sf.V4, epsilon: sf.Scalar):
    """Innovation r = Log(R_hat^T R_meas) (body) and H = -dr/d dx (3x15), so that r ~ H dx + noise."""
    dx = sf.M(15, 1, sf.symbols("dx:15"))
    R_hat = _rot(q)
    R_meas = _rot(q_meas)
    r_true = sf.V3((R_hat * sf.Rot3.from_tangent(sf.V3(dx[6:9]), epsilon=epsilon)).local_coordinates(
        R_meas, epsilon=epsilon))
    r = sf.V3(R_hat.local_coordinates(R_meas, epsilon=epsilon))
    H = -r_true.jacobian(dx).subs({s: 0 for s in dx})
    return r, H


def magnetometer_observation(q: sf.V4, field_world: sf.V3, epsilon: sf.Scalar):
    """h = R^T m_world (body, calibrated: no hard/soft iron) and H = dh/d dx (3x15)."""
    dx = sf.M(15, 1, sf.symbols("dx:15"))
    R = _rot(q) * sf.Rot3.from_tangent(sf.V3(dx[6:9]), epsilon=epsilon)
    h_true = R.inverse() * field_world
    h = _rot(q).inverse() * field_world
    H = h_true.jacobian(dx).subs({s: 0 for s in dx})
    return h, H


FUNCTIONS = {
    "imu_step_jacobians": (imu_step_jacobians, ("F", "G")),
    "position_observation": (position_observation, ("h", "H")),
    "attitude_observation": (attitude_observation, ("r", "H")),
    "magnetometer_observation": (magnetometer_observation, ("h", "H")),
}


def generate(out_dir: Path = OUT) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    config = codegen.PythonConfig(use_numba=True, reshape_vectors=True)
    for name, (func, outputs) in FUNCTIONS.items():
        cg = codegen.Codegen.function(func=func, config=config, output_names=list(outputs))
        with tempfile.TemporaryDirectory() as tmp:
            data = cg.generate_function(output_dir=Path(tmp), skip_directory_nesting=True)
            src = Path(data.generated_files[0])
            target = out_dir / f"{name}.py"
            text = src.read_text()
            # numba's cache keeps the compiled kernels between runs, as for the rest of the loop; they
            # keep the GIL, as the loop's kernels do (flightstack/jit.py says why).
            text = re.sub(r"@numba\.njit\b(\(\))?", "@numba.njit(cache=True, nogil=False)", text)
            # Only plain arrays cross these functions: the runtime needs neither sym nor symforce.
            text = text.replace("import sym\n", "")
            target.write_text(text)
            written.append(target)
    (out_dir / "__init__.py").write_text(
        '"""Generated by flightstack/estimation/derivation/derive_ekf.py (SymForce). Do not edit."""\n')
    return written


if __name__ == "__main__":
    for path in generate():
        print(f"wrote {path}")

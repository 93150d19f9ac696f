"""Checks against independent answers: the bounded wrench fit against scipy.optimize.lsq_linear with
the same weights, and the frames module against pymavlink's own quaternion code and fixed values."""

import math

import numpy as np
import pytest
from pymavlink.quaternion import Quaternion
from pymavlink.rotmat import Matrix3, Vector3
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from flightstack.allocation.wrench_fit import BoundedWrenchFit
from flightstack.vehicle.params import load_vehicle
from flightstack.model import frames

TORQUE_WEIGHT = 10.0
REGULARIZATION = 1e-6


def weighted_lsq(A, w, lo, hi):
    """The fit's problem written as one bounded least squares: |W(Au - w)|^2 + eps |u|^2."""
    sqrt_w = np.array([1, 1, 1, TORQUE_WEIGHT, TORQUE_WEIGHT, TORQUE_WEIGHT], float)
    n = A.shape[1]
    C = np.vstack([sqrt_w[:, None] * A, math.sqrt(REGULARIZATION) * np.eye(n)])
    d = np.concatenate([sqrt_w * w, np.zeros(n)])
    res = lsq_linear(C, d, bounds=(lo, hi), method="bvls", tol=1e-14)
    return res.x, lambda u: float(np.sum((C @ u - d) ** 2))


@pytest.mark.parametrize("seed", range(8))
def test_bounded_wrench_fit_equals_lsq_linear_for_infeasible_requests(seed):
    v = load_vehicle()
    A, lo, hi = v.allocation_matrix, v.thrust_min, v.thrust_max
    fit = BoundedWrenchFit(A, lo, hi, torque_weight=TORQUE_WEIGHT, regularization=REGULARIZATION)
    rng = np.random.default_rng(seed)
    u_far = hi * rng.uniform(1.5, 4.0, size=hi.size) * rng.choice([-1, 1], size=hi.size)
    w = A @ u_far                                          # far outside what the bounds allow
    u = fit.solve(w)
    u_ref, cost = weighted_lsq(A, w, lo, hi)
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    assert cost(u) == pytest.approx(cost(u_ref), rel=1e-6)
    assert np.allclose(A @ u, A @ u_ref, atol=1e-3)          # the realized wrench is the optimum's
    assert np.allclose(u, u_ref, atol=1e-2)
    # Infeasible indeed: the unbounded best fit leaves the box.
    unbounded = np.linalg.lstsq(A, w, rcond=None)[0]
    assert np.any(unbounded > hi) or np.any(unbounded < lo)


def random_rotations(count=50, seed=3):
    return Rotation.random(count, random_state=seed).as_matrix()


def test_rotation_to_quaternion_equals_pymavlinks():
    for R in random_rotations():
        ours = frames.rotation_to_quaternion(R)
        theirs = np.array(Quaternion(Matrix3(*(Vector3(*row) for row in R))).q)
        theirs = theirs if theirs[0] >= 0 else -theirs
        assert np.allclose(ours, theirs, atol=1e-9), (ours, theirs)


def test_quaternion_to_rotation_equals_pymavlinks():
    rng = np.random.default_rng(4)
    for q in rng.normal(size=(50, 4)):
        q /= np.linalg.norm(q)
        dcm = Quaternion(list(q)).dcm
        theirs = np.array([[dcm.a.x, dcm.a.y, dcm.a.z], [dcm.b.x, dcm.b.y, dcm.b.z], [dcm.c.x, dcm.c.y, dcm.c.z]])
        assert np.allclose(frames.quaternion_to_rotation(q), theirs, atol=1e-12)


def test_euler_zyx_equals_pymavlinks():
    for R in random_rotations():
        q = frames.rotation_to_quaternion(R)
        assert np.allclose(frames.euler_zyx(R), Quaternion(list(q)).euler, atol=1e-9)


@pytest.mark.parametrize("R_enu_flu, q_ned_frd", [
    # Level, nose east (ENU x): in NED the nose points east, yaw +90 deg.
    (np.eye(3), (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))),
    # Level, nose north (ENU y): yaw 0 in NED, the identity quaternion.
    (np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), (1.0, 0.0, 0.0, 0.0)),
    # Nose north, rolled right 90 deg (FLU left axis pointing up): NED roll +90 deg.
    (np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)),
])
def test_attitude_to_ned_fixed_values(R_enu_flu, q_ned_frd):
    q = frames.rotation_to_quaternion(frames.attitude_to_ned(R_enu_flu))
    assert np.allclose(q, q_ned_frd, atol=1e-12), q


def test_enu_ned_fixed_values():
    assert np.array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])   # east 1, north 2, up 3
    assert np.array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])

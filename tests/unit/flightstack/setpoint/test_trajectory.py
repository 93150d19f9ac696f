"""The 7th-order rest-to-rest profile and pose segments: boundary conditions and derivatives."""

import numpy as np
import pytest

from flightstack.model.equations import so3_log
from flightstack.setpoint.trajectory import paper_trajectory, rest_to_rest_profile


def test_profile_boundary_conditions():
    T = 7.0
    s0, ds0, dds0 = rest_to_rest_profile(0.0, T)
    s1, ds1, dds1 = rest_to_rest_profile(1.0, T)
    assert (s0, ds0, dds0) == (0.0, 0.0, 0.0)
    assert abs(s1 - 1) < 1e-12 and abs(ds1) < 1e-12 and abs(dds1) < 1e-12
    # Jerk vanishes at both ends too: finite difference of the acceleration.
    h = 1e-6
    assert abs(rest_to_rest_profile(h / T, T)[2]) / h < 1e-6
    assert abs(rest_to_rest_profile(0.5, T)[0] - 0.5) < 1e-12


def test_reference_derivatives_match_finite_differences():
    traj = paper_trajectory()
    h = 1e-5
    for t in (3.0, 17.5, 29.0, 41.2):
        a, b, c = traj.sample(t - h), traj.sample(t), traj.sample(t + h)
        assert np.allclose((c.position - a.position) / (2 * h), b.velocity, atol=1e-8)
        assert np.allclose((c.velocity - a.velocity) / (2 * h), b.acceleration, atol=1e-8)
        # Body rate: R^T dR/dt = hat(w).
        w_fd = so3_log(b.attitude.T @ c.attitude) / h
        assert np.allclose(w_fd, b.angular_velocity, atol=1e-5)
        assert np.allclose((c.angular_velocity - a.angular_velocity) / (2 * h), b.angular_acceleration, atol=1e-7)


def test_vectorized_rows_equal_scalar_samples():
    from flightstack.planning import rhno
    traj = paper_trajectory()
    t = np.linspace(-1.0, 61.0, 997)
    rows = traj.sample_rows(t)
    scalar = rhno.pack_stage([traj.sample(x) for x in t])
    assert np.max(np.abs(rows - scalar)) < 1e-12


def test_profile_peak_to_mean_is_the_profiles_own_peak_speed():
    """The constant the navigator sizes its legs with is the rest-to-rest profile's peak speed times T."""
    from flightstack.setpoint.trajectory import PROFILE_PEAK_TO_MEAN, rest_to_rest_profile

    duration = 3.0
    peak = max(rest_to_rest_profile(tau, duration)[1] for tau in np.linspace(0.0, 1.0, 10001)) * duration
    assert PROFILE_PEAK_TO_MEAN == pytest.approx(peak, rel=1e-9)

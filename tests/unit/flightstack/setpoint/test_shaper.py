"""Jerk-limited setpoint shaping: the limits hold on random steps, the shaped reference ends at the
setpoint, and the planner predicts with exactly the references the loop will track."""

import numpy as np
import pytest

from flightstack.navigation import Commander, NavMode
from flightstack.model.equations import so3_exp, so3_log
from flightstack.messages import Reference
from flightstack.setpoint.shaper import SetpointShaper, ShaperLimits

DT = 0.002


def _at_rest():
    z = np.zeros(3)
    return Reference(z.copy(), z.copy(), z.copy(), np.eye(3), z.copy(), z.copy())


@pytest.mark.parametrize("seed", range(4))
def test_limits_hold_on_random_steps_and_the_reference_ends_at_the_setpoint(seed):
    rng = np.random.default_rng(seed)
    limits = ShaperLimits(xy_vel_max=rng.uniform(0.3, 2.0), z_vel_max_up=rng.uniform(0.3, 1.5),
                          z_vel_max_dn=rng.uniform(0.3, 1.5), acc_hor_max=rng.uniform(0.5, 3.0),
                          acc_up_max=rng.uniform(0.5, 3.0), acc_down_max=rng.uniform(0.5, 3.0),
                          jerk_max=rng.uniform(2.0, 10.0), rate_max=rng.uniform(0.3, 2.0),
                          rate_acc_max=rng.uniform(0.5, 4.0), rate_jerk_max=rng.uniform(2.0, 20.0))
    shaper = SetpointShaper(DT, limits)
    shaper.reset(_at_rest())
    for step in range(3):
        target_p = rng.uniform(-2.0, 2.0, 3)
        target_R = so3_exp(rng.uniform(-1.5, 1.5, 3))
        shaper.set_target(target_p, target_R)
        lin, ang = [], []
        for _ in range(int(25.0 / DT)):
            ref = shaper.step()
            lin.append(shaper.lin.copy())
            ang.append(shaper.ang.copy())
        lin, ang = np.array(lin), np.array(ang)
        v, a = lin[:, :, 1], lin[:, :, 2]
        jerk = np.diff(a, axis=0) / DT
        tol = 1e-9
        assert np.abs(v[:, :2]).max() <= limits.xy_vel_max + tol
        assert v[:, 2].max() <= limits.z_vel_max_up + tol and -v[:, 2].min() <= limits.z_vel_max_dn + tol
        assert np.abs(a[:, :2]).max() <= limits.acc_hor_max + tol
        assert a[:, 2].max() <= limits.acc_up_max + tol and -a[:, 2].min() <= limits.acc_down_max + tol
        assert np.abs(jerk).max() <= limits.jerk_max * (1 + 1e-9)
        assert np.abs(ang[:, :, 1]).max() <= limits.rate_max + tol
        assert np.abs(ang[:, :, 2]).max() <= limits.rate_acc_max + tol
        assert np.abs(np.diff(ang[:, :, 2], axis=0) / DT).max() <= limits.rate_jerk_max * (1 + 1e-9)
        # It gets there, at rest, and does not overshoot on the way.
        assert np.abs(ref.position - target_p).max() < 1e-4
        assert np.linalg.norm(so3_log(ref.attitude.T @ target_R)) < 1e-4
        assert np.abs(ref.velocity).max() < 1e-4
        start = lin[0, :, 0]
        for i in range(3):
            lo, hi = sorted((start[i], target_p[i]))
            assert lo - 1e-6 <= lin[:, i, 0].min() and lin[:, i, 0].max() <= hi + 1e-6


def test_a_step_is_a_smooth_reference_not_a_step():
    shaper = SetpointShaper(DT)
    shaper.reset(_at_rest())
    shaper.set_target(np.array([1.0, 0.0, 0.0]), np.eye(3))
    first = shaper.step()
    assert 0.0 < first.position[0] < 1e-6          # one tick moves by j dt^3 / 6 at most
    assert first.acceleration[0] <= ShaperLimits().jerk_max * DT + 1e-12


def _commander_in_offboard():
    c = Commander(DT)
    c._tick = 1000                            # a stream needs two setpoints within a second
    c.offboard_setpoint(np.array([0.0, 0.0, 2.0]), np.eye(3))
    c._tick = 1100
    c.offboard_setpoint(np.array([0.0, 0.0, 2.0]), np.eye(3))
    assert c.set_mode(NavMode.OFFBOARD).accepted
    return c


def test_preview_rows_are_the_references_the_loop_will_track():
    c = _commander_in_offboard()
    c.armed, c.landed = True, False
    target_R = so3_exp(np.array([0.3, -0.8, 0.5]))
    c.offboard_setpoint(np.array([1.5, -0.7, 3.0]), target_R)
    tick = 1100
    c.update(tick)
    rows = c.preview_source(tick).rows(tick, 320)
    refs = []
    for k in range(tick, tick + 320):
        if k > tick:
            c.offboard_setpoint(np.array([1.5, -0.7, 3.0]), target_R)     # the stream goes on
            ref = c.update(k)
        else:
            ref = c._current_reference()
        refs.append(np.concatenate([ref.position, ref.velocity, ref.acceleration, ref.attitude.ravel(),
                                    ref.angular_velocity, ref.angular_acceleration]))
    assert np.abs(rows[1:] - np.array(refs)[1:]).max() < 1e-12
    assert np.abs(rows[0] - refs[0]).max() < 1e-12
    assert np.linalg.norm(rows[-1, 3:6]) > 0.05          # still moving: the rows are not trivial



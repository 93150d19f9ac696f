"""The paper's claim on the paper scenario: CiLQR smooths the motors and tracks better than MBNO.

Both runs are full 60 s lockstep flights with the default settings (about 25 s of CPU for CiLQR).
"""

import pytest

from sitl.runner import run_scenario


@pytest.fixture(scope="module")
def both(vehicle):
    return run_scenario("paper", "mbno", vehicle=vehicle).metrics, run_scenario("paper", "cilqr", vehicle=vehicle).metrics


def test_cilqr_smooths_the_oscillating_window(both):
    mbno, cilqr = both
    assert cilqr["u_act_tv_30_37s_total"] < mbno["u_act_tv_30_37s_total"]
    assert cilqr["u_act_tv_total"] < mbno["u_act_tv_total"]


def test_cilqr_tracks_position_better(both):
    mbno, cilqr = both
    assert cilqr["pos_err_mean_m"] < mbno["pos_err_mean_m"]
    assert cilqr["pos_err_rms_m"] < mbno["pos_err_rms_m"]


def test_cilqr_keeps_motors_off_zero_more_often(both):
    mbno, cilqr = both
    assert cilqr["ticks_with_motor_at_zero"] < mbno["ticks_with_motor_at_zero"]
    assert cilqr["planner_fallback_windows"] == 0

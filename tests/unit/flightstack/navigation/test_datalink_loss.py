"""GCS link loss (COM_DL_LOSS_T, NAV_DLL_ACT) in the commander, driven by scripted ticks (no UDP):
the action comes COM_DL_LOSS_T after the last GCS heartbeat, only while armed and only once a GCS
was seen, and each NAV_DLL_ACT value does what PX4's does."""

from __future__ import annotations

import pytest

from flightstack.navigation import Commander, CommanderParams, NavMode
from flightstack.navigation.status import DataLinkLossAction
from test_navigation import DT, Follower, airborne


def _params(timeout: float, action: DataLinkLossAction) -> CommanderParams:
    return CommanderParams(datalink_loss_timeout=timeout, datalink_loss_action=int(action))


@pytest.mark.parametrize("timeout", [5.0, 8.0])
def test_land_comes_com_dl_loss_t_after_the_last_heartbeat(timeout):
    f = airborne(_params(timeout, DataLinkLossAction.LAND))
    c = f.c
    c.gcs_heartbeat()
    heard_at = f.tick
    f.until(lambda: c.mode == NavMode.LAND, int(2 * timeout / DT))
    assert (f.tick - heard_at) * DT == pytest.approx(timeout, abs=2 * DT)
    assert c.gcs_lost and "Failsafe: data link lost, action land" in c.drain()[1]
    f.until(lambda: not c.armed, 20000)                                       # lands and disarms


def test_heartbeats_keep_the_link_and_no_gcs_seen_means_no_failsafe():
    f = airborne(_params(5.0, DataLinkLossAction.LAND))
    c = f.c
    for _ in range(int(10.0 / DT)):                  # 10 s, no GCS ever: nothing to lose
        f.step()
    assert c.mode == NavMode.LOITER and not c.gcs_lost
    for n in range(int(10.0 / DT)):                  # a heartbeat a second for 10 s: alive
        if n % int(1.0 / DT) == 0:
            c.gcs_heartbeat()
        f.step()
    assert c.mode == NavMode.LOITER and not c.gcs_lost


def test_disarmed_vehicle_takes_no_action():
    c = Commander(DT, _params(5.0, DataLinkLossAction.LAND))
    f = Follower(c)
    c.gcs_heartbeat()
    for _ in range(int(6.0 / DT)):
        f.step()
    assert not c.gcs_lost and c.mode == NavMode.POSCTL


@pytest.mark.parametrize("action, mode, armed", [
    (DataLinkLossAction.DISABLED, NavMode.LOITER, True),
    (DataLinkLossAction.HOLD, NavMode.LOITER, True),
    (DataLinkLossAction.RTL, NavMode.RTL, True),
    (DataLinkLossAction.LAND, NavMode.LAND, True),
    (DataLinkLossAction.DISARM, NavMode.POSCTL, False),
    (DataLinkLossAction.TERMINATE, NavMode.POSCTL, False),
])
def test_each_action(action, mode, armed):
    f = airborne(_params(5.0, action), altitude=2.0)
    c = f.c
    assert c.reposition(c.home + [3.0, 0.0, 2.0]).accepted          # away from home, so RTL is a return
    f.until(lambda: c.mode == NavMode.LOITER and not c.navigator.on_leg, 20000)
    c.gcs_heartbeat()
    f.until(lambda: c.gcs_lost, int(6.0 / DT))
    f.step()
    assert c.mode == mode and c.armed == armed


def test_regained_link_is_reported_and_the_next_loss_acts_again():
    f = airborne(_params(5.0, DataLinkLossAction.HOLD))
    c = f.c
    c.gcs_heartbeat()
    f.until(lambda: c.gcs_lost, int(6.0 / DT))
    c.gcs_heartbeat()
    assert not c.gcs_lost and "Data link regained" in c.drain()[1]
    f.until(lambda: c.gcs_lost, int(6.0 / DT))

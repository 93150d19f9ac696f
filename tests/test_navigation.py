"""Commander, navigator and land detector driven directly by scripted ticks (no UDP, no plant).

The vehicle is an ideal follower: each tick's estimate is the previous tick's reference, with the
ground at home height (below it the estimate rests on the ground). That is all the navigation
modules see of a vehicle, so each test checks their logic alone, as PX4 tests its classes.
"""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.commander import (Commander, CommanderParams, LandDetector, LandDetectorParams, MissionItem,
                                   Navigator, NavMode, VehicleStatus)
from flightstack.messages import Reference, StateEstimate
from flightstack.navigation.land_detector import LandingChange

DT = 0.002                    # s, the loop's 500 Hz
OFFBOARD_EVERY = 10           # ticks between offboard setpoints (50 Hz)
ROTORS = 8


def estimate_at(tick: int, position, velocity=(0.0, 0.0, 0.0), attitude=None) -> StateEstimate:
    return StateEstimate(tick, np.array(position, float), np.array(velocity, float),
                         np.eye(3) if attitude is None else attitude, np.zeros(3), np.zeros(ROTORS))


class Follower:
    """Scripted ticks: feeds the commander the estimate of a vehicle that tracks the reference exactly."""

    def __init__(self, commander: Commander) -> None:
        self.c = commander
        self.tick = 0
        self.ref: Reference = commander.update(0, estimate_at(0, commander.home))

    def _estimate(self) -> StateEstimate:
        p, v = self.ref.position.copy(), self.ref.velocity.copy()
        if p[2] <= self.c.home[2]:                 # resting on the ground
            p[2], v = self.c.home[2], np.zeros(3)
        return estimate_at(self.tick, p, v, self.ref.attitude)

    def step(self, offboard_target=None) -> Reference:
        self.tick += 1
        if offboard_target is not None and self.tick % OFFBOARD_EVERY == 0:
            assert self.c.offboard_setpoint(offboard_target, np.eye(3)).accepted
        self.ref = self.c.update(self.tick, self._estimate())
        return self.ref

    def until(self, done, limit: int, offboard_target=None) -> int:
        """Step until done() holds; returns the number of ticks it took."""
        for n in range(1, limit + 1):
            self.step(offboard_target)
            if done():
                return n
        raise AssertionError(f"not done within {limit} ticks (mode {self.c.mode})")


def airborne(params: CommanderParams | None = None, altitude: float = 2.0) -> Follower:
    c = Commander(DT, params)
    f = Follower(c)
    assert c.arm().accepted and c.takeoff(altitude).accepted
    f.until(lambda: c.mode == NavMode.LOITER, 5000)
    return f


# -- commander: arming ---------------------------------------------------------------------------
def test_arming_refused_without_an_estimate_then_accepted_on_the_ground():
    c = Commander(DT)
    result = c.arm()
    assert not result.accepted and "estimate" in result.reason and not c.armed
    c.update(0, estimate_at(0, np.zeros(3)))
    assert not c.arm(estimate_ok=False).accepted
    assert c.arm().accepted and c.armed and c.drain()[1] == ["Armed"]


def test_arming_refused_when_not_landed():
    c = Commander(DT)
    c.update(0, estimate_at(0, [0.0, 0.0, 1.0]))         # 1 m up: the land detector says flying
    assert not c.landed
    result = c.arm()
    assert not result.accepted and "not landed" in result.reason and not c.armed


def test_takeoff_climbs_to_the_altitude_then_loiters():
    c = Commander(DT)
    f = Follower(c)
    assert not c.takeoff(3.0).accepted                    # disarmed
    result = c.takeoff(3.0) if c.arm().accepted else None
    assert result.accepted and not result.reason and c.mode == NavMode.TAKEOFF   # above MIS_TAKEOFF_ALT: as asked
    ticks = f.until(lambda: c.mode != NavMode.TAKEOFF, 5000)
    assert c.mode == NavMode.LOITER and not c.landed
    assert f.ref.position[2] == pytest.approx(3.0, abs=1e-9)
    assert np.linalg.norm(f.ref.velocity) < 1e-9
    # The 7th-order leg peaks at 2.1875 times its mean speed: 3 m at 1 m/s peak take 6.5625 s.
    assert ticks == pytest.approx(2.1875 * 3.0 / c.params.climb_speed / DT, abs=1)


def test_land_detects_touchdown_then_auto_disarms_after_com_disarm_land():
    f = airborne()
    c = f.c
    assert c.land().accepted and c.mode == NavMode.LAND
    f.until(lambda: c.landed, 10000)
    assert "Landing detected" in c.drain()[1] and c.armed
    ticks = f.until(lambda: not c.armed, 5000)
    assert ticks == pytest.approx(c.params.disarm_after_land / DT, abs=1)
    assert c.mode == NavMode.POSCTL and "Auto-disarmed after landing" in c.drain()[1]


# -- navigator: missions -----------------------------------------------------------------------
def test_mission_of_two_waypoints_reaches_them_in_order_and_ends_in_loiter():
    f = airborne()
    c = f.c
    wp = [np.array([1.0, 0.0, 2.0]), np.array([1.0, 1.0, 2.5])]
    assert c.set_mission([MissionItem("waypoint", wp[0]), MissionItem("waypoint", wp[1])]).accepted
    c.drain()
    assert c.mission_start().accepted and c.mode == NavMode.MISSION
    reached = []
    positions = {}

    def finished() -> bool:
        events, _ = c.drain()
        for kind, seq in events:
            if kind == "reached":
                reached.append(seq)
                positions[seq] = f.ref.position.copy()
        return c.mode != NavMode.MISSION

    f.until(finished, 20000)
    assert reached == [0, 1] and c.mode == NavMode.LOITER
    for seq in (0, 1):
        assert np.allclose(positions[seq], wp[seq], atol=1e-9)


def test_navigator_reposition_directly():
    status = VehicleStatus(DT, np.zeros(3), armed=True)
    land = LandDetector(landed=False)
    nav = Navigator(status, CommanderParams(), land)
    target = np.array([0.5, -0.5, 1.0])
    assert nav.reposition(target, np.array([0.0, 0.0, 0.5])).accepted and status.mode == NavMode.LOITER
    assert nav.on_leg
    while nav.on_leg:
        status.tick += 1
        ref = nav.update()
    assert np.allclose(ref.position, target, atol=1e-9)
    assert not nav.reposition(np.array([500.0, 0.0, 1.0])).accepted       # outside the geofence
    land.landed = True
    assert not nav.reposition(target).accepted                              # not flying


# -- commander: offboard and its loss failsafe ------------------------------------------------
def test_offboard_refused_without_a_stream_accepted_with_one():
    f = airborne()
    c = f.c
    assert not c.set_mode(NavMode.OFFBOARD).accepted
    target = np.array([0.3, 0.0, 2.0])
    assert c.offboard_setpoint(target, np.eye(3)).accepted
    assert not c.set_mode(NavMode.OFFBOARD).accepted        # one setpoint is no stream
    for _ in range(OFFBOARD_EVERY):
        f.step(target)
    assert c.set_mode(NavMode.OFFBOARD).accepted and c.mode == NavMode.OFFBOARD
    f.until(lambda: abs(f.ref.position[0] - target[0]) < 1e-3, 5000, offboard_target=target)


def _offboard_loss_ticks(loss_timeout: float, hold_then_land: float) -> tuple[int, int]:
    """Ticks from the last setpoint to LOITER, then from LOITER to LAND."""
    f = airborne(CommanderParams(offboard_loss_timeout=loss_timeout, offboard_hold_then_land=hold_then_land))
    c = f.c
    target = np.array([0.0, 0.0, 2.0])
    for _ in range(2 * OFFBOARD_EVERY):
        f.step(target)
    assert c.set_mode(NavMode.OFFBOARD).accepted
    f.until(lambda: f.tick % OFFBOARD_EVERY == 0, 2 * OFFBOARD_EVERY, offboard_target=target)   # last setpoint now
    assert c.mode == NavMode.OFFBOARD
    to_hold = f.until(lambda: c.mode != NavMode.OFFBOARD, 5000)
    assert c.mode == NavMode.LOITER and "Failsafe: offboard setpoints lost, holding" in c.drain()[1]
    to_land = f.until(lambda: c.mode != NavMode.LOITER, 5000)
    assert c.mode == NavMode.LAND and "Failsafe: no offboard setpoints, landing" in c.drain()[1]
    return to_hold, to_land


@pytest.mark.parametrize("loss_timeout, hold_then_land", [(0.8, 5.0), (0.3, 1.5), (3.0, 2.0)])
def test_offboard_loss_holds_after_com_of_loss_t_then_lands_after_com_obl_land_t(loss_timeout, hold_then_land):
    to_hold, to_land = _offboard_loss_ticks(loss_timeout, hold_then_land)
    # A setpoint is stamped with the last tick's time (it arrives between ticks), so the loss
    # comes COM_OF_LOSS_T after the tick before the last setpoint, also for a COM_OF_LOSS_T longer
    # than the 1 s stream window (which used to end the stream first, ignoring the parameter).
    assert to_hold + 1 == pytest.approx(loss_timeout / DT, abs=1)
    assert to_land == pytest.approx(hold_then_land / DT, abs=1)


# -- land detector -----------------------------------------------------------------------------
def test_slow_descent_at_ground_height_is_landed():
    d = LandDetector(landed=False)
    p = d.params
    assert d.update(p.max_ground_height * 0.5, p.max_ground_speed * 0.9) == LandingChange.LANDED and d.landed


@pytest.mark.parametrize("height_factor, speed_factor", [(1.5, 0.5), (0.5, 1.1)])
def test_above_the_height_or_faster_than_the_speed_threshold_is_not_landed(height_factor, speed_factor):
    d = LandDetector(landed=False)
    p = d.params
    assert d.update(p.max_ground_height * height_factor, p.max_ground_speed * speed_factor) is None
    assert not d.landed


def test_thresholds_are_parameters():
    assert LandDetectorParams() == LandDetectorParams(max_ground_height=0.03, max_ground_speed=0.2, takeoff_height=0.1)
    high = LandDetector(LandDetectorParams(max_ground_height=0.1), landed=False)
    assert high.update(0.05, 0.0) == LandingChange.LANDED
    low = LandDetector(LandDetectorParams(max_ground_height=0.01), landed=False)
    assert low.update(0.05, 0.0) is None


def test_no_touchdown_when_not_meant_to_come_down():
    d = LandDetector(landed=False)
    assert d.update(0.0, 0.0, may_touch_down=lambda: False) is None and not d.landed


def test_takeoff_needs_the_takeoff_height():
    d = LandDetector()
    p = d.params
    assert d.update((p.max_ground_height + p.takeoff_height) / 2, 0.0) is None and d.landed   # hysteresis band
    assert d.update(p.takeoff_height * 1.5, 0.0) == LandingChange.TOOK_OFF and not d.landed


def test_commander_uses_the_land_detector_parameters():
    params = CommanderParams(land_detector=LandDetectorParams(takeoff_height=1.0))
    c = Commander(DT, params)
    c.update(0, estimate_at(0, [0.0, 0.0, 0.5]))
    assert c.landed                                 # 0.5 m is below this detector's takeoff height
    c.update(1, estimate_at(1, [0.0, 0.0, 1.5]))
    assert not c.landed

"""Commander, navigator and land detector driven directly by scripted ticks (no UDP, no plant).

The vehicle is an ideal follower: each tick's estimate is the previous tick's reference, with the
ground at home height (below it the estimate rests on the ground). That is all the navigation
modules see of a vehicle, so each test checks their logic alone, as PX4 tests its classes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from flightstack.navigation import (Commander, CommanderParams, LandDetector, LandDetectorParams, MissionItem,
                                   MissionState, Navigator, NavMode, VehicleStatus)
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


# -- navigator: the mission items PX4 flies (DO_CHANGE_SPEED, loiters, delay, DO_JUMP, ROI, ...) --
# Independent answers: the rest-to-rest profile s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7
# written out here (numpy's polynomial, scipy's root finder), not taken from flightstack.setpoint.trajectory.
PROFILE = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])
PEAK_TO_MEAN = float(max(PROFILE.deriv()(np.linspace(0, 1, 100001))))     # 2.1875


def _tau_at_fraction(fraction: float) -> float:
    """Normalized time at which the profile has covered ``fraction`` of the leg."""
    return brentq(lambda tau: PROFILE(tau) - fraction, 0.0, 1.0, xtol=1e-12)


def _fly_mission(f: Follower, items, limit: int = 40000, until=None):
    """Upload and start items; step until the mission ends (or until()); returns [(tick, seq)] reached."""
    c = f.c
    assert c.set_mission(items).accepted
    c.drain()
    start = f.tick
    assert c.mission_start().accepted and c.mission_state == MissionState.ACTIVE
    reached = []

    def done() -> bool:
        for kind, seq in c.drain()[0]:
            if kind == "reached":
                reached.append((f.tick - start, seq))
        return until() if until is not None else c.mode != NavMode.MISSION

    f.until(done, limit)
    return reached


def _yaw(R) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def test_every_item_is_reached_including_the_last_and_the_mission_completes():
    f = airborne()
    c = f.c
    assert c.mission_state == MissionState.NO_MISSION
    items = [MissionItem("waypoint", np.array([1.0, 0.0, 2.5])), MissionItem("change_speed", np.zeros(3), speed=0.5),
             MissionItem("delay", np.zeros(3), hold=0.2), MissionItem("waypoint", np.array([0.0, 0.0, 2.5]))]
    assert c.set_mission(items).accepted and c.mission_state == MissionState.NOT_STARTED
    reached = _fly_mission(f, items)
    assert [seq for _, seq in reached] == [0, 1, 2, 3]
    assert c.mission_state == MissionState.COMPLETE and c.mode == NavMode.LOITER


def test_loiter_time_counts_from_entering_the_acceptance_radius():
    """4 m at 1 m/s peak: T = 8.75 s; NAV_ACC_RAD 2 m is entered half-way (the profile is symmetric),
    so a 5 s loiter ends at T/2 + 5 s, not T + 5 s."""
    f = airborne()
    params = f.c.params
    assert params.acceptance_radius == 2.0
    leg = PEAK_TO_MEAN * 4.0 / params.cruise_speed
    reached = _fly_mission(f, [MissionItem("loiter_time", np.array([4.0, 0.0, 2.5]), hold=5.0)])
    assert reached[0][1] == 0
    assert reached[0][0] == pytest.approx((leg / 2 + 5.0) / DT, abs=2)
    # A loiter shorter than the rest of the leg: reached when the leg arrives (rest-to-rest).
    f2 = airborne()
    reached = _fly_mission(f2, [MissionItem("loiter_time", np.array([4.0, 0.0, 2.5]), hold=1.0)])
    assert reached[0][0] == pytest.approx(leg / DT, abs=2)


@pytest.mark.parametrize("radius", [0.5, 1.0])
def test_waypoint_acceptance_radius_param2_starts_the_hold(radius):
    f = airborne()
    hold, distance = 4.0, 4.0
    leg = PEAK_TO_MEAN * distance / f.c.params.cruise_speed
    inside = leg * _tau_at_fraction(1.0 - radius / distance)
    reached = _fly_mission(f, [MissionItem("waypoint", np.array([distance, 0.0, 2.5]), hold=hold,
                                           acceptance_radius=radius)])
    assert reached[0][0] == pytest.approx(max(leg, inside + hold) / DT, abs=2)


class OffsetFollower(Follower):
    """A follower that sits ``offset`` m north of the reference, across the leg (a vehicle that
    never quite gets there, and never passes through the waypoint)."""

    offset = np.array([0.0, 0.3, 0.0])

    def _estimate(self) -> StateEstimate:
        e = super()._estimate()
        return estimate_at(e.tick, e.position + (0 if self.c.landed else self.offset), e.velocity, e.attitude)


@pytest.mark.parametrize("radius, reaches", [(0.2, False), (0.5, True)])
def test_a_waypoint_is_not_reached_outside_its_acceptance_radius(radius, reaches):
    c = Commander(DT)
    f = OffsetFollower(c)
    assert c.arm().accepted and c.takeoff(3.0).accepted
    f.until(lambda: c.mode == NavMode.LOITER, 10000)
    assert c.set_mission([MissionItem("waypoint", np.array([1.0, 0.0, 3.0]), acceptance_radius=radius)]).accepted
    c.drain()
    assert c.mission_start().accepted
    for _ in range(int(3 * PEAK_TO_MEAN / DT)):          # three times the leg
        f.step()
    reached = [seq for kind, seq in c.drain()[0] if kind == "reached"]
    assert reached == ([0] if reaches else [])
    assert c.mission_state == (MissionState.COMPLETE if reaches else MissionState.ACTIVE)


def test_delay_holds_for_its_time_in_ticks():
    f = airborne()
    reached = _fly_mission(f, [MissionItem("delay", np.zeros(3), hold=1.5)])
    assert reached == [(round(1.5 / DT), 0)]
    assert np.linalg.norm(f.ref.velocity) == 0.0


def test_loiter_unlimited_stays_until_moved_on():
    f = airborne()
    c = f.c
    target = np.array([1.0, 1.0, 2.5])
    items = [MissionItem("loiter_unlim", target), MissionItem("waypoint", np.array([0.0, 0.0, 2.5]))]
    reached = _fly_mission(f, items, limit=20000, until=lambda: f.tick > 20000)
    assert reached == [] and c.mode == NavMode.MISSION and np.allclose(f.ref.position, target, atol=1e-9)
    assert c.set_mission_current(1).accepted
    f.until(lambda: c.mode != NavMode.MISSION, 20000)
    assert c.mission_state == MissionState.COMPLETE


def test_change_speed_sets_the_peak_speed_of_the_next_legs():
    f = airborne()
    speed = 0.4
    items = [MissionItem("change_speed", np.zeros(3), speed=speed), MissionItem("waypoint", np.array([2.0, 0.0, 2.5])),
             MissionItem("change_speed", np.zeros(3), speed=-1.0),          # -1: no change (MAVLink)
             MissionItem("waypoint", np.array([2.0, 1.0, 2.5]))]
    c = f.c
    assert c.set_mission(items).accepted
    assert c.mission_start().accepted
    peak = {1: 0.0, 3: 0.0}
    while c.mode == NavMode.MISSION:
        f.step()
        if c.mission_current in peak:
            peak[c.mission_current] = max(peak[c.mission_current], float(np.linalg.norm(f.ref.velocity)))
    assert peak[1] == pytest.approx(speed, rel=1e-3) and peak[3] == pytest.approx(speed, rel=1e-3)
    assert c.params.cruise_speed == 1.0 and speed < c.params.cruise_speed


@pytest.mark.parametrize("asked, expected", [(100.0, 5.0), (3.0, 3.0), (0.0, 1.0), (-2.0, 1.0)])
def test_change_speed_is_limited_to_5_m_s_and_reset_to_mpc_xy_cruise_by_zero_or_minus_two(asked, expected):
    """5 m/s: MPC_XY_CRUISE's upper bound; 1 m/s: MPC_XY_CRUISE's default (the test's own numbers)."""
    f = airborne()
    c = f.c
    items = [MissionItem("change_speed", np.zeros(3), speed=0.4), MissionItem("change_speed", np.zeros(3), speed=asked),
             MissionItem("waypoint", np.array([12.0, 0.0, 2.5]))]
    assert c.set_mission(items).accepted and c.mission_start().accepted
    peak = 0.0
    while c.mode == NavMode.MISSION:
        f.step()
        peak = max(peak, float(np.linalg.norm(f.ref.velocity)))
    assert c.params.cruise_speed == 1.0
    assert peak == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize("repeat", [0, 1, 3])
def test_do_jump_repeats_the_loop_its_repeat_count_times(repeat):
    """PX4's MissionBase: a DO_JUMP jumps while its count is below the repeat count, then goes on:
    the loop is flown 1 + repeat times."""
    f = airborne()
    a, b, end = np.array([1.0, 0.0, 2.5]), np.array([1.0, 1.0, 2.5]), np.array([0.0, 0.0, 2.5])
    items = [MissionItem("waypoint", a), MissionItem("waypoint", b),
             MissionItem("jump", np.zeros(3), jump_target=0, repeat=repeat), MissionItem("waypoint", end)]
    reached = [seq for _, seq in _fly_mission(f, items, limit=200000)]
    assert reached == [0, 1, 2] * (1 + repeat) + [3]
    assert np.allclose(f.ref.position, end, atol=1e-9)
    # Started again after completion: the counters start again too.
    reached_again = [seq for _, seq in _fly_mission(f, items, limit=200000)]
    assert reached_again == reached


def test_roi_turns_the_vehicle_to_face_it_and_roi_none_releases_it():
    f = airborne()
    c = f.c
    roi = np.array([5.0, 3.0, 0.0])
    wp = np.array([1.0, -1.0, 2.5])
    items = [MissionItem("set_roi", roi), MissionItem("waypoint", wp),
             MissionItem("roi_none", np.zeros(3)), MissionItem("waypoint", np.array([1.0, 0.0, 2.5]))]
    assert c.set_mission(items).accepted and c.mission_start().accepted
    yaws = {}
    while c.mode == NavMode.MISSION:
        seq = c.mission_current
        f.step()
        for kind, s in c.drain()[0]:
            if kind == "reached":
                yaws[s] = (_yaw(f.ref.attitude), f.ref.attitude.copy())
    # Facing the ROI from the takeoff point, then from the waypoint, level both times.
    assert yaws[0][0] == pytest.approx(math.atan2(3.0, 5.0), abs=1e-6)
    assert yaws[1][0] == pytest.approx(math.atan2(roi[1] - wp[1], roi[0] - wp[0]), abs=1e-6)
    assert yaws[1][1][2, 2] == pytest.approx(1.0, abs=1e-9)
    # After DO_SET_ROI_NONE a waypoint without a yaw keeps the attitude.
    assert yaws[3][0] == pytest.approx(yaws[1][0], abs=1e-9)
    del seq


def test_pause_holds_the_position_and_resume_continues_the_current_item():
    f = airborne()
    c = f.c
    far, home_wp = np.array([4.0, 0.0, 2.5]), np.array([0.0, 0.0, 2.5])
    assert c.set_mission([MissionItem("waypoint", far), MissionItem("waypoint", home_wp)]).accepted
    assert c.mission_start().accepted
    for _ in range(2000):                                  # 4 s into the 8.75 s leg
        f.step()
    assert c.set_mode(NavMode.LOITER).accepted and c.mission_state == MissionState.PAUSED
    paused_at = f.ref.position.copy()
    assert 0.5 < paused_at[0] < 3.5
    for _ in range(2500):
        f.step()
        assert np.array_equal(f.ref.position, paused_at) and not np.any(f.ref.velocity)
    assert [e for e in c.drain()[0] if e[0] == "reached"] == []
    assert c.mission_start().accepted and c.mission_current == 0 and c.mission_state == MissionState.ACTIVE
    reached = []
    while c.mode == NavMode.MISSION:
        f.step()
        reached += [(s, f.ref.position.copy()) for kind, s in c.drain()[0] if kind == "reached"]
    assert [s for s, _ in reached] == [0, 1]
    assert np.allclose(reached[0][1], far, atol=1e-9) and np.allclose(reached[1][1], home_wp, atol=1e-9)


def test_mode_change_to_mission_resumes_a_paused_mission():
    f = airborne()
    c = f.c
    assert c.set_mission([MissionItem("waypoint", np.array([1.0, 0.0, 2.5])),
                          MissionItem("waypoint", np.array([2.0, 0.0, 2.5]))]).accepted
    assert c.mission_start().accepted
    f.until(lambda: c.mission_current == 1, 20000)
    assert c.set_mode(NavMode.POSCTL).accepted and c.mission_state == MissionState.PAUSED
    assert c.set_mode(NavMode.MISSION).accepted and c.mission_current == 1


@pytest.mark.parametrize("item, why", [
    (MissionItem("jump", np.zeros(3), jump_target=5, repeat=1), "jump to 5"),
    (MissionItem("loiter_time", np.array([500.0, 0.0, 2.0]), hold=1.0), "outside the flight envelope"),
    (MissionItem("delay", np.zeros(3), hold=float("nan")), "hold time"),
])
def test_infeasible_items_are_rejected_naming_the_item(item, why):
    c = Commander(DT)
    result = c.set_mission([MissionItem("waypoint", np.array([1.0, 0.0, 2.0])), item])
    assert not result.accepted and "item 1" in result.reason and why in result.reason


# -- navigator: takeoff altitude as PX4's Takeoff::set_takeoff_position ------------------------
@pytest.mark.parametrize("asked, warned", [(0.5, True), (-486.0, True), (float("nan"), False), (None, False)])
def test_takeoff_below_mis_takeoff_alt_climbs_to_it(asked, warned):
    c = Commander(DT)
    f = Follower(c)
    assert c.arm().accepted
    result = c.takeoff(asked)
    assert result.accepted and result.reason == "Using minimum takeoff altitude: 2.50 m" and result.warning == warned
    f.until(lambda: c.mode == NavMode.LOITER, 10000)
    assert f.ref.position[2] == pytest.approx(c.params.takeoff_altitude, abs=1e-9)


def test_takeoff_within_10_cm_below_the_minimum_is_raised_silently_and_above_the_envelope_denied():
    c = Commander(DT)
    Follower(c)
    assert c.arm().accepted
    assert not c.takeoff(60.0).accepted
    result = c.takeoff(2.45)
    assert result.accepted and not result.reason

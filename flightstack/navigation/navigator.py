"""Navigator: missions, maneuvers and offboard setpoints -> the reference (PX4's navigator, no I/O).

Maneuvers (takeoff, land, return, reposition, mission legs) are 7th-order rest-to-rest full-pose
segments from the current reference, so the reference never jumps; offboard setpoints are steps,
tracked through the jerk-limited :class:`~flightstack.setpoint.shaper.SetpointShaper`. The navigator has no
lock: the commander calls it under its own. Command methods return a :class:`CommandResult`
saying why when they refuse.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightstack.model.equations import so3_exp, so3_log
from flightstack.messages import Reference, StateEstimate
from flightstack.setpoint.sources import HeldPreview, ReferencePreview, TrajectoryPreview
from flightstack.setpoint.shaper import SetpointShaper
from flightstack.setpoint.trajectory import PROFILE_PEAK_TO_MEAN, PoseSegment, PoseTrajectory
from flightstack.navigation.land_detector import LandDetector
from flightstack.navigation.offboard import AngularSetpoint, AxisMode, LinearSetpoint, OffboardSetpoint
from flightstack.navigation.params import MAX_CRUISE_SPEED, CommanderParams
from flightstack.navigation.status import CommandResult, MissionState, NavMode, VehicleStatus

MIN_LEG_DURATION = 1.0             # s   shortest leg, so that tiny moves are not violent
LAND_TARGET_DEPTH = 0.3            # m   a landing aims below the ground so that contact, not the profile, ends it
TAKEOFF_COMPLAIN_MARGIN = 0.1      # m   a takeoff altitude this much below MIS_TAKEOFF_ALT is warned about (PX4)
MIN_ENVELOPE_HEIGHT = -0.5         # m   lowest accepted setpoint height relative to home
STREAM_WINDOW = 1.0                # s   setpoints within this window count towards a stream
STREAM_MIN_SETPOINTS = 2           # a stream is at least this many setpoints in the window (> 2 Hz)
STREAM_STAMPS_KEPT = 20            # setpoint stamps kept (more than a window's worth at any rate that matters)
INSTANT_ITEMS_PER_TICK = 64        # items without a leg (speed, jump, ROI) done per tick at most: a loop of
                                   # them with a large DO_JUMP repeat count spreads over ticks, never blocks one
ROI_MIN_DISTANCE = 0.1             # m   closer than this (horizontally) to the ROI, keep the yaw
HOLD_EPSILON = 1e-9                # s   hold times compare with this slack (tick times are multiples of dt)


class MissionKind(enum.Enum):
    """What a mission item does (the MAVLink command it comes from in parentheses)."""

    TAKEOFF = "takeoff"              # climb to position[2] above home (NAV_TAKEOFF); done at once when flying
    WAYPOINT = "waypoint"            # fly to position, stay ``hold`` s once within the acceptance radius (NAV_WAYPOINT)
    LAND = "land"                    # fly above position, descend, reached on touchdown (NAV_LAND)
    RTL = "rtl"                      # return and land; ends the mission (NAV_RETURN_TO_LAUNCH)
    LOITER_TIME = "loiter_time"      # fly to position, stay ``hold`` s there (NAV_LOITER_TIME)
    LOITER_UNLIM = "loiter_unlim"    # fly to position, stay until moved on (NAV_LOITER_UNLIM)
    DELAY = "delay"                  # stay ``hold`` s where the vehicle is (NAV_DELAY)
    CHANGE_SPEED = "change_speed"    # cruise speed of the next legs: ``speed`` (DO_CHANGE_SPEED)
    JUMP = "jump"                    # go to item ``jump_target``, ``repeat`` times (DO_JUMP)
    SET_ROI = "set_roi"              # face position from now on (DO_SET_ROI_LOCATION)
    ROI_NONE = "roi_none"            # stop facing the ROI (DO_SET_ROI_NONE)


#: Kinds whose position must be inside the flight envelope (the vehicle goes there).
VISITED_KINDS = (MissionKind.WAYPOINT, MissionKind.LOITER_TIME, MissionKind.LOITER_UNLIM)


@dataclass(frozen=True)
class MissionItem:
    """One mission item in the local frame (ENU, z up).

    kind: a :class:`MissionKind` (or its value, e.g. "waypoint").
    rotation: the turn from the previous item's attitude, a rotation vector in that body frame [rad]
    (so a full turn, as in the paper's maneuver, is expressible); zero: turn to ``yaw`` if finite.
    hold: s to stay after arriving (waypoint, loiter time, delay). duration: s for the leg; 0 picks
    one from the cruise speed and turn rate. yaw: heading at the end of the leg, ENU [rad] (NaN:
    keep). acceptance_radius: m (0: NAV_ACC_RAD). speed: m/s for the next legs (change speed; NaN
    or -1: no change, other values <= 0: back to MPC_XY_CRUISE). jump_target, repeat: DO_JUMP's.
    """

    kind: MissionKind
    position: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold: float = 0.0
    duration: float = 0.0
    yaw: float = math.nan
    acceptance_radius: float = 0.0
    speed: float = math.nan
    jump_target: int = 0
    repeat: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", MissionKind(self.kind))


def rest(position: np.ndarray, attitude: np.ndarray) -> Reference:
    """A reference at rest at the pose (position ENU [m], attitude (3, 3))."""
    z = np.zeros(3)
    return Reference(np.array(position, float), z.copy(), z.copy(), np.array(attitude, float), z.copy(), z.copy())


def rotation_between(R_from: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """Rotation vector phi (body frame of R_from) with R_to = R_from Exp(phi), |phi| <= pi."""
    return so3_log(R_from.T @ R_to)


def level_attitude(yaw: float) -> np.ndarray:
    """The level attitude with heading ``yaw`` (ENU, from east towards north) [rad]."""
    return so3_exp(np.array([0.0, 0.0, yaw]))


class Navigator:
    """The reference source: the held pose, the active leg, or the shaped offboard setpoint."""

    def __init__(self, status: VehicleStatus, params: CommanderParams, land: LandDetector,
                 initial_attitude: np.ndarray | None = None) -> None:
        self.status = status
        self.params = params
        self.land_detector = land
        R0 = np.eye(3) if initial_attitude is None else np.asarray(initial_attitude, float)
        self._hold = rest(status.home, R0)
        self._trajectory: PoseTrajectory | None = None
        self._leg_end = math.inf
        self.mission: list[MissionItem] = []
        self.mission_current = 0
        self._mission_started = False          # since the upload (a paused mission continues)
        self._mission_complete = False
        self._jumps_done: dict[int, int] = {}  # DO_JUMP item -> jumps made (PX4's do_jump_current_count)
        self._mission_speed: float | None = None   # m/s set by DO_CHANGE_SPEED (None: MPC_XY_CRUISE)
        self._roi: np.ndarray | None = None        # ENU [m] the vehicle faces (DO_SET_ROI_LOCATION)
        self._item_target: np.ndarray | None = None   # where the current item is reached (None: anywhere)
        self._item_hold = 0.0                  # s to stay once within the acceptance radius
        self._arrived_at: float | None = None  # s when the vehicle came within it
        self._item_starters = {
            MissionKind.TAKEOFF: self._start_takeoff, MissionKind.WAYPOINT: self._start_visit,
            MissionKind.LOITER_TIME: self._start_visit, MissionKind.LOITER_UNLIM: self._start_visit,
            MissionKind.LAND: self._start_land, MissionKind.RTL: lambda item: self._return_home(),
            MissionKind.DELAY: self._start_delay, MissionKind.CHANGE_SPEED: self._start_change_speed,
            MissionKind.JUMP: self._start_jump, MissionKind.SET_ROI: self._start_set_roi,
            MissionKind.ROI_NONE: self._start_roi_none,
        }
        self._offboard: OffboardSetpoint | None = None     # the latest setpoint, parts merged
        self._offboard_new = False                          # not yet given to the shaper
        self._offboard_stamps: list[float] = []
        # Offboard setpoints are steps; the loop tracks them through the jerk-limited shaper.
        self._shaper = SetpointShaper(status.dt, params.shaper)

    # -- state the commander reads -------------------------------------------------------------
    @property
    def landed(self) -> bool:
        return self.land_detector.landed

    @property
    def on_leg(self) -> bool:
        """Whether a maneuver (a leg) is being flown."""
        return self._trajectory is not None

    @property
    def held(self) -> Reference:
        """The pose held when no leg or offboard setpoint drives the reference."""
        return self._hold

    def current_reference(self) -> Reference:
        if self._trajectory is not None:
            return self._trajectory.sample(self.status.now)
        if self.status.mode == NavMode.OFFBOARD and self._offboard is not None:
            return self._shaper.current()
        return self._hold

    def leg_descending(self) -> bool:
        """Whether the active leg is coming down now (so that a touchdown is expected)."""
        return self._trajectory is not None and self._trajectory.sample(self.status.now).velocity[2] <= 0

    def within_envelope(self, p: Any) -> bool:
        """Whether p (3,) ENU [m] is finite and inside the geofence around home."""
        p = np.asarray(p, float)
        home, prm = self.status.home, self.params
        return bool(np.all(np.isfinite(p)) and np.linalg.norm(p[:2] - home[:2]) <= prm.max_distance
                    and MIN_ENVELOPE_HEIGHT <= p[2] - home[2] <= prm.max_altitude)

    # -- holding -------------------------------------------------------------------------------
    def hold_at(self, estimate: StateEstimate) -> None:
        """Hold the estimated pose (arming, disarmed on the ground)."""
        self._hold = rest(estimate.position, estimate.attitude)

    def stop(self, estimate: StateEstimate | None) -> None:
        """Abandon the active leg (disarming); hold the estimated pose if there is one."""
        self._trajectory = None
        if estimate is not None:
            self.hold_at(estimate)

    def finish_leg(self) -> None:
        """Hold where the reference is now, at rest."""
        ref = self.current_reference()
        self._hold = rest(ref.position, ref.attitude)
        self._trajectory = None

    def touch_down(self, estimate: StateEstimate) -> None:
        """Landing detected: hold the pose on the ground; a mission's landing item is reached."""
        self._trajectory = None
        self.hold_at(estimate)
        if self.status.mode == NavMode.MISSION and self.mission[self.mission_current].kind == MissionKind.LAND:
            self._leg_end = self.status.now
            self._item_reached()

    # -- maneuvers -------------------------------------------------------------------------------
    def _leg(self, position: Any, rotation: Any = None, duration: float = 0.0, speed: float | None = None) -> float:
        """Start a rest-to-rest leg from the current reference; returns its end time [s]."""
        start = self.current_reference()
        p0, R0 = start.position.copy(), start.attitude.copy()
        phi = np.zeros(3) if rotation is None else np.asarray(rotation, float)
        now = self.status.now
        if duration <= 0:
            distance = float(np.linalg.norm(np.asarray(position) - p0))
            duration = max(MIN_LEG_DURATION, PROFILE_PEAK_TO_MEAN * distance / (speed or self.params.cruise_speed),
                           PROFILE_PEAK_TO_MEAN * float(np.linalg.norm(phi)) / self.params.turn_rate)
        seg = PoseSegment(now, duration, p0, np.asarray(position, float), R0, phi)
        self._trajectory = PoseTrajectory([seg])
        return now + duration

    def _climb_to(self, altitude: float, hold: float = 0.0) -> None:
        """A vertical leg to ``altitude`` [m] above home at the climb speed, then ``hold`` s."""
        p = self.current_reference().position.copy()
        p[2] = self.status.home[2] + altitude
        self._leg_end = self._leg(p, speed=self.params.climb_speed) + hold

    def _descend(self) -> None:
        """A vertical leg down through the ground at the landing speed."""
        p = self.current_reference().position.copy()
        p[2] = self.status.home[2] - LAND_TARGET_DEPTH
        self._leg_end = self._leg(p, speed=self.params.land_speed)

    def _return_home(self) -> None:
        p = self.status.home.copy()
        p[2] += self.params.rtl_altitude
        self._leg_end = self._leg(p)

    def takeoff(self, altitude: float | None = None) -> CommandResult:
        """Climb to ``altitude`` [m] above home. As PX4's Takeoff::set_takeoff_position, an altitude
        below MIS_TAKEOFF_ALT (or none, or NaN) is raised to it, with a warning when one was asked."""
        if not self.status.armed:
            return CommandResult(False, "Takeoff denied: disarmed")
        if not self.landed:
            return CommandResult(False, "Takeoff denied: already flying")
        minimum = self.params.takeoff_altitude
        asked = altitude is not None and math.isfinite(altitude)
        alt = max(altitude, minimum) if asked else minimum
        if alt > self.params.max_altitude:
            return CommandResult(False, f"Takeoff denied: altitude {alt:.1f} m above {self.params.max_altitude} m")
        self._climb_to(alt)
        self.status.set_mode(NavMode.TAKEOFF)
        if not asked or altitude < minimum - TAKEOFF_COMPLAIN_MARGIN:
            return CommandResult(True, f"Using minimum takeoff altitude: {minimum:.2f} m", warning=asked)
        return CommandResult(True)

    def land(self) -> CommandResult:
        if not self.status.armed:
            return CommandResult(False, "Land denied: disarmed")
        if self.landed:
            return CommandResult(True, "already landed")
        self._descend()
        self.status.set_mode(NavMode.LAND)
        return CommandResult(True)

    def rtl(self) -> CommandResult:
        if not self.status.armed or self.landed:
            return CommandResult(False, "Return denied: not flying")
        self._return_home()
        self.status.set_mode(NavMode.RTL)
        return CommandResult(True)

    def reposition(self, position: np.ndarray, rotation: np.ndarray | None = None) -> CommandResult:
        if not self.status.armed or self.landed:
            return CommandResult(False, "Reposition denied: not flying")
        if not self.within_envelope(position):
            return CommandResult(False, "Reposition denied: target outside the flight envelope")
        self._leg_end = self._leg(position, rotation)
        self.status.set_mode(NavMode.LOITER)
        return CommandResult(True)

    # -- missions ------------------------------------------------------------------------------
    @property
    def mission_state(self) -> MissionState:
        """PX4's mission state (MISSION_CURRENT.mission_state): derived, so that every way of
        leaving AUTO.MISSION (a mode change, a failsafe) pauses the mission."""
        if not self.mission:
            return MissionState.NO_MISSION
        if self._mission_complete:
            return MissionState.COMPLETE
        if not self._mission_started:
            return MissionState.NOT_STARTED
        return MissionState.ACTIVE if self.status.mode == NavMode.MISSION else MissionState.PAUSED

    def set_mission(self, items: list[MissionItem]) -> CommandResult:
        for i, item in enumerate(items):
            problem = self._item_problem(item, len(items))
            if problem:
                return CommandResult(False, f"Mission rejected: item {i} {problem}")
            if item.kind == MissionKind.JUMP and item.jump_target == i:
                return CommandResult(False, f"Mission rejected: item {i} jumps to itself")
        if self.status.mode == NavMode.MISSION and self.status.armed:
            return CommandResult(False, "Mission rejected: a mission is being flown")
        self.mission = list(items)
        self.mission_current = 0
        self._mission_started = self._mission_complete = False
        return CommandResult(True)

    def _item_problem(self, item: MissionItem, count: int) -> str:
        """Why an item cannot be flown ("" if it can)."""
        if item.kind in VISITED_KINDS and not self.within_envelope(item.position):
            return "outside the flight envelope"
        if item.kind == MissionKind.SET_ROI and not np.all(np.isfinite(item.position)):
            return "ROI not finite"
        if not (math.isfinite(item.hold) and item.hold >= 0):
            return f"hold time {item.hold} s"
        if not (math.isfinite(item.acceptance_radius) and item.acceptance_radius >= 0):
            return f"acceptance radius {item.acceptance_radius} m"
        if item.kind == MissionKind.JUMP and not (0 <= item.jump_target < count and item.repeat >= 0):
            return f"jump to {item.jump_target} x{item.repeat}"
        return ""

    def mission_start(self, first: int | None = None) -> CommandResult:
        """Fly the mission from item ``first``; None: continue a paused mission from its current
        item, else start from item 0. A start from the beginning resets the DO_JUMP counters, the
        mission speed and the ROI."""
        if not self.mission:
            return CommandResult(False, "Mission denied: no mission uploaded")
        if not self.status.armed:
            return CommandResult(False, "Mission denied: disarmed")
        if first is not None and not 0 <= first < len(self.mission):
            return CommandResult(False, f"Mission denied: no item {first}")
        fresh = not self._mission_started or self._mission_complete
        if fresh:
            self._jumps_done = {}
            self._mission_speed = None
            self._roi = None
        if first is None:
            first = 0 if fresh else self.mission_current
        self.mission_current = first
        self._mission_started, self._mission_complete = True, False
        self.status.set_mode(NavMode.MISSION)
        self._start_item()
        return CommandResult(True)

    def set_mission_current(self, seq: int) -> CommandResult:
        """Make item seq the current one (restarting it if a mission is being flown)."""
        if not 0 <= seq < len(self.mission):
            return CommandResult(False, f"no mission item {seq}")
        self.mission_current = seq
        self._mission_complete = False
        if self.status.mode == NavMode.MISSION:
            self._start_item()
        return CommandResult(True)

    def _start_item(self) -> None:
        """Start the current item from the current reference: its leg, its target and hold time."""
        item = self.mission[self.mission_current]
        self._item_target, self._item_hold, self._arrived_at = None, 0.0, None
        self._leg_end = self.status.now
        self._item_starters[item.kind](item)
        if self._item_target is None:
            self._arrived_at = self.status.now      # reached where it starts: the hold counts from now

    def _start_takeoff(self, item: MissionItem) -> None:
        if self.landed:      # MIS_TAKEOFF_ALT is the lowest takeoff altitude, in a mission too (PX4)
            self._climb_to(max(item.position[2] - self.status.home[2], self.params.takeoff_altitude))
            self._item_target = self._trajectory.segments[0].position_end

    def _start_visit(self, item: MissionItem) -> None:
        """Waypoint, loiter time, loiter unlimited: fly there, stay the hold time once within reach."""
        self._leg_end = self._leg(item.position, self._visit_rotation(item), item.duration, self._mission_speed)
        self._item_target = np.asarray(item.position, float)
        self._item_hold = math.inf if item.kind == MissionKind.LOITER_UNLIM else item.hold

    def _visit_rotation(self, item: MissionItem) -> np.ndarray:
        """The turn of a leg to item: its own full-pose rotation, else to face the ROI, else to its yaw."""
        if np.any(item.rotation != 0):
            return item.rotation
        yaw = item.yaw
        if self._roi is not None:
            offset = self._roi[:2] - np.asarray(item.position, float)[:2]
            if np.linalg.norm(offset) >= ROI_MIN_DISTANCE:
                yaw = math.atan2(offset[1], offset[0])
        if not math.isfinite(yaw):
            return np.zeros(3)
        return rotation_between(self.current_reference().attitude, level_attitude(yaw))

    def _start_land(self, item: MissionItem) -> None:
        p = np.array([item.position[0], item.position[1], self.current_reference().position[2]])
        self._leg_end = self._leg(p, duration=item.duration)

    def _start_delay(self, item: MissionItem) -> None:
        self._item_hold = item.hold

    def _start_change_speed(self, item: MissionItem) -> None:
        if math.isfinite(item.speed) and item.speed != -1.0:          # NaN, -1: no change (MAVLink)
            # Limited as MPC_XY_CRUISE is (PX4 limits a mission's speed to its maximum speed).
            self._mission_speed = min(item.speed, MAX_CRUISE_SPEED) if item.speed > 0 else None

    def _start_set_roi(self, item: MissionItem) -> None:
        """Face the ROI now (a turn in place), and at the end of every later leg."""
        self._roi = np.asarray(item.position, float)
        ref = self.current_reference()
        offset = self._roi[:2] - ref.position[:2]
        if np.linalg.norm(offset) >= ROI_MIN_DISTANCE:
            turn = rotation_between(ref.attitude, level_attitude(math.atan2(offset[1], offset[0])))
            self._leg_end = self._leg(ref.position, turn)

    def _start_roi_none(self, item: MissionItem) -> None:
        self._roi = None

    def _start_jump(self, item: MissionItem) -> None:
        """Nothing to fly: the jump itself happens when the item is reached (``_next_item``)."""

    def _within_acceptance(self, estimate: StateEstimate | None) -> bool:
        """Whether the vehicle is within the current item's acceptance (NAV_ACC_RAD horizontally,
        NAV_MC_ALT_RAD vertically), as PX4's MissionBlock::is_mission_item_reached."""
        if self._item_target is None:
            return True
        item = self.mission[self.mission_current]
        radius = item.acceptance_radius if item.acceptance_radius > 0 else self.params.acceptance_radius
        p = estimate.position if estimate is not None else self.current_reference().position
        offset = p - self._item_target
        return bool(np.linalg.norm(offset[:2]) <= radius and abs(offset[2]) <= self.params.altitude_acceptance)

    def _mission_update(self, estimate: StateEstimate | None) -> None:
        """One tick of the mission: end the leg, note the arrival, reach the item after its hold."""
        for _ in range(INSTANT_ITEMS_PER_TICK):
            item = self.mission[self.mission_current]
            now = self.status.now
            leg_done = now >= self._leg_end
            if item.kind == MissionKind.LAND:
                if leg_done and self._trajectory is not None:
                    if self._trajectory.segments[0].position_end[2] > self.status.home[2]:
                        # Above the landing point: now descend (still AUTO.MISSION, as PX4); the
                        # item is reached when the landing is detected.
                        self._descend()
                        return
                    self._item_reached()          # the descent ended without a detected touchdown
                return
            if self._arrived_at is None and self._within_acceptance(estimate):
                self._arrived_at = now
            if leg_done and self._trajectory is not None:
                self.finish_leg()
            if not leg_done or self._arrived_at is None or now - self._arrived_at < self._item_hold - HOLD_EPSILON:
                return
            if not self._item_reached():
                return
            # The next item started: one without a leg nor a hold (speed, jump, ROI) is done this tick.

    def _item_reached(self) -> bool:
        """Report the current item reached, then go on; False when the mission ended."""
        seq = self.mission_current
        item = self.mission[seq]
        self.status.events.append(("reached", seq))
        if item.kind == MissionKind.RTL:
            self._finish_mission()
            self.land()
            return False
        nxt = self._next_item(seq, item)
        if nxt >= len(self.mission):
            self._finish_mission()
            self.status.set_mode(NavMode.LOITER)
            self.status.messages.append("Mission finished, loitering")
            return False
        self.mission_current = nxt
        self._start_item()
        return True

    def _next_item(self, seq: int, item: MissionItem) -> int:
        """The item after ``seq``: DO_JUMP goes to its target while its count is below its repeat
        count (then on), as PX4's MissionBase."""
        if item.kind == MissionKind.JUMP:
            done = self._jumps_done.get(seq, 0)
            if done < item.repeat:
                self._jumps_done[seq] = done + 1
                return item.jump_target
        return seq + 1

    def _finish_mission(self) -> None:
        self._mission_complete = True
        if self._trajectory is None or self.status.now >= self._leg_end:
            self.finish_leg()

    # -- offboard --------------------------------------------------------------------------------
    def offboard_setpoint(self, position: np.ndarray | None = None, attitude: np.ndarray | None = None) -> CommandResult:
        """A 6-DoF pose setpoint: position (3,) ENU [m] and/or attitude (3, 3) (None: keep)."""
        return self.offboard_target(OffboardSetpoint(
            None if position is None else LinearSetpoint.hold(position),
            None if attitude is None else AngularSetpoint(np.asarray(attitude, float), np.zeros(3))))

    def offboard_target(self, setpoint: OffboardSetpoint) -> CommandResult:
        """Any offboard setpoint (:mod:`.offboard`); parts left None keep the previous ones."""
        if not all(np.all(np.isfinite(a)) for a in setpoint.arrays()):
            return CommandResult(False, "Offboard setpoint rejected: not finite")
        linear = setpoint.linear
        if linear is not None:
            tracked = [i for i, m in enumerate(linear.modes) if m == AxisMode.POSITION]
            probe = self.current_reference().position.copy()
            probe[tracked] = linear.position[tracked]
            if not self.within_envelope(probe):
                return CommandResult(False, "Offboard setpoint rejected: outside the flight envelope")
        ref = self.current_reference()
        previous = self._offboard
        if linear is None:
            linear = previous.linear if previous is not None else LinearSetpoint.hold(ref.position)
        angular = setpoint.angular
        if angular is None:
            angular = previous.angular if previous is not None else AngularSetpoint(ref.attitude.copy(), np.zeros(3))
        self._offboard = OffboardSetpoint(linear, angular, setpoint.force_body, setpoint.torque_body)
        self._offboard_new = True
        self._offboard_stamps.append(self.status.now)
        self._offboard_stamps = self._offboard_stamps[-STREAM_STAMPS_KEPT:]
        return CommandResult(True)

    def _apply_offboard(self, estimate: StateEstimate | None) -> Reference:
        """Step the shaper toward the offboard setpoint. A new setpoint replaces the targets (which
        then move along their feed-forward until the next). While a force (torque) is given directly,
        the shaped position (attitude) follows the estimate, its rates within the shaper's limits,
        so that leaving it is bumpless."""
        sp, shaper = self._offboard, self._shaper
        if self._offboard_new:
            lin = sp.linear
            shaper.set_linear(lin.modes, lin.position, lin.velocity, lin.acceleration)
            shaper.set_angular(sp.angular.attitude, sp.angular.rate)
            self._offboard_new = False
        if estimate is not None and sp.force_body is not None:
            shaper.sync_linear(estimate.position, estimate.velocity, np.zeros(3), clip=True)
        if estimate is not None and sp.torque_body is not None:
            shaper.sync_angular(estimate.attitude, estimate.angular_velocity, np.zeros(3), clip=True)
        ref = shaper.step()
        ref.force_body, ref.torque_body = sp.force_body, sp.torque_body
        return ref

    def offboard_streaming(self) -> bool:
        """Whether offboard setpoints arrive as a stream (at least STREAM_MIN_SETPOINTS within the
        window ending at the latest one) and the latest is no older than COM_OF_LOSS_T. The window
        ends at the latest setpoint, not now, so that a COM_OF_LOSS_T longer than the window still
        decides when the stream is lost."""
        stamps = self._offboard_stamps
        if len(stamps) < STREAM_MIN_SETPOINTS:
            return False
        last = stamps[-1]
        in_window = sum(1 for t in stamps if last - t <= STREAM_WINDOW)
        return in_window >= STREAM_MIN_SETPOINTS and self.status.now - last <= self.params.offboard_loss_timeout

    @property
    def has_offboard_setpoint(self) -> bool:
        return self._offboard is not None

    def start_offboard(self) -> None:
        """Entering OFFBOARD: shape from the reference tracked so far (no jump), leaving any leg."""
        self._shaper.set_limits(self.params.shaper)
        self._shaper.reset(self.current_reference())
        self._trajectory = None
        self._offboard_new = self._offboard is not None

    def hold_offboard(self) -> None:
        """Offboard lost: hold where the shaped reference is (at rest), if offboard ever had a setpoint."""
        if self._offboard is not None:
            shaped = self._shaper.current()
            self._hold = rest(shaped.position, shaped.attitude)

    def set_shaper_limits(self, **changes: float) -> None:
        """Change offboard shaping limits (ShaperLimits fields); they apply from the next tick."""
        self.params.shaper = dataclasses.replace(self.params.shaper, **changes)
        self._shaper.set_limits(self.params.shaper)

    # -- loop side -----------------------------------------------------------------------------
    def update(self, estimate: StateEstimate | None = None) -> Reference:
        """The reference for this tick (status.tick): runs the mission (``estimate`` decides the
        acceptance radius; None: the reference), ends finished legs, steps the offboard shaper."""
        mode = self.status.mode
        if mode == NavMode.MISSION and self.mission:
            self._mission_update(estimate)
        elif self._trajectory is not None and self.status.now >= self._leg_end and mode != NavMode.LAND:
            if mode == NavMode.RTL:
                self.land()
            else:
                self.finish_leg()
                if mode == NavMode.TAKEOFF:
                    self.status.set_mode(NavMode.LOITER)
        if self.status.mode == NavMode.OFFBOARD and self._offboard is not None and self._trajectory is None:
            return self._apply_offboard(estimate)
        return self.current_reference()

    def preview_source(self) -> ReferencePreview:
        """For the planner: the active leg (trajectories are immutable), the offboard shaper's
        future (a copy of its state run forward), else the held pose."""
        if self._trajectory is not None:
            return TrajectoryPreview(self._trajectory, self.status.dt)
        if self.status.mode == NavMode.OFFBOARD and self._offboard is not None:
            return self._shaper.preview()
        return HeldPreview.of(self.current_reference())


__all__ = ["MissionItem", "MissionKind", "Navigator", "level_attitude", "rest", "rotation_between"]

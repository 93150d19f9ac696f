"""Missions: PX4's Mission navigator mode (src/modules/navigator/mission*.cpp), no I/O.

The uploaded items in the local frame (:class:`MissionItem`, ENU, z up) and the current one, flown
through the navigator's legs: each item starts a leg from the current reference (waypoints and
loiters fly there and hold once within the acceptance radius, NAV_ACC_RAD and NAV_MC_ALT_RAD; a
landing descends until the land detector says so), DO_JUMP repeats, DO_CHANGE_SPEED sets the
cruise speed of the legs that follow, DO_SET_ROI faces a point. The mission state MAVLink reports
is derived, so that every way of leaving AUTO.MISSION pauses it. The commander calls it under its
lock, as it calls the navigator.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from flightstack.messages import StateEstimate
from flightstack.navigation.params import MAX_CRUISE_SPEED
from flightstack.navigation.poses import level_attitude, rotation_between
from flightstack.navigation.status import CommandResult, MissionState, NavMode

if TYPE_CHECKING:
    from flightstack.navigation.navigator import Navigator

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


class Mission:
    """The items and the current one (``items``, ``current``), flown through ``nav``'s legs."""

    def __init__(self, nav: Navigator) -> None:
        self.nav = nav
        self.status = nav.status
        self.items: list[MissionItem] = []
        self.current = 0
        self._started = False                  # since the upload (a paused mission continues)
        self._complete = False
        self._jumps_done: dict[int, int] = {}  # DO_JUMP item -> jumps made (PX4's do_jump_current_count)
        self._speed: float | None = None       # m/s set by DO_CHANGE_SPEED (None: MPC_XY_CRUISE)
        self._roi: np.ndarray | None = None    # ENU [m] the vehicle faces (DO_SET_ROI_LOCATION)
        self._item_target: np.ndarray | None = None   # where the current item is reached (None: anywhere)
        self._item_hold = 0.0                  # s to stay once within the acceptance radius
        self._arrived_at: float | None = None  # s when the vehicle came within it
        self._item_starters = {
            MissionKind.TAKEOFF: self._start_takeoff, MissionKind.WAYPOINT: self._start_visit,
            MissionKind.LOITER_TIME: self._start_visit, MissionKind.LOITER_UNLIM: self._start_visit,
            MissionKind.LAND: self._start_land, MissionKind.RTL: lambda item: self.nav.return_home(),
            MissionKind.DELAY: self._start_delay, MissionKind.CHANGE_SPEED: self._start_change_speed,
            MissionKind.JUMP: self._start_jump, MissionKind.SET_ROI: self._start_set_roi,
            MissionKind.ROI_NONE: self._start_roi_none,
        }

    @property
    def landing(self) -> bool:
        """Whether the current item is a landing (a touchdown reaches it)."""
        return bool(self.items) and self.items[self.current].kind == MissionKind.LAND

    @property
    def state(self) -> MissionState:
        """PX4's mission state (MISSION_CURRENT.mission_state): derived, so that every way of
        leaving AUTO.MISSION (a mode change, a failsafe) pauses the mission."""
        if not self.items:
            return MissionState.NO_MISSION
        if self._complete:
            return MissionState.COMPLETE
        if not self._started:
            return MissionState.NOT_STARTED
        return MissionState.ACTIVE if self.status.mode == NavMode.MISSION else MissionState.PAUSED

    def upload(self, items: list[MissionItem]) -> CommandResult:
        for i, item in enumerate(items):
            problem = self._item_problem(item, len(items))
            if problem:
                return CommandResult(False, f"Mission rejected: item {i} {problem}")
            if item.kind == MissionKind.JUMP and item.jump_target == i:
                return CommandResult(False, f"Mission rejected: item {i} jumps to itself")
        if self.status.mode == NavMode.MISSION and self.status.armed:
            return CommandResult(False, "Mission rejected: a mission is being flown")
        self.items = list(items)
        self.current = 0
        self._started = self._complete = False
        return CommandResult(True)

    def _item_problem(self, item: MissionItem, count: int) -> str:
        """Why an item cannot be flown ("" if it can)."""
        if item.kind in VISITED_KINDS and not self.nav.within_envelope(item.position):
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

    def start(self, first: int | None = None) -> CommandResult:
        """Fly the mission from item ``first``; None: continue a paused mission from its current
        item, else start from item 0. A start from the beginning resets the DO_JUMP counters, the
        mission speed and the ROI."""
        if not self.items:
            return CommandResult(False, "Mission denied: no mission uploaded")
        if not self.status.armed:
            return CommandResult(False, "Mission denied: disarmed")
        if first is not None and not 0 <= first < len(self.items):
            return CommandResult(False, f"Mission denied: no item {first}")
        fresh = not self._started or self._complete
        if fresh:
            self._jumps_done = {}
            self._speed = None
            self._roi = None
        if first is None:
            first = 0 if fresh else self.current
        self.current = first
        self._started, self._complete = True, False
        self.status.set_mode(NavMode.MISSION)
        self._start_item()
        return CommandResult(True)

    def set_current(self, seq: int) -> CommandResult:
        """Make item seq the current one (restarting it if a mission is being flown)."""
        if not 0 <= seq < len(self.items):
            return CommandResult(False, f"no mission item {seq}")
        self.current = seq
        self._complete = False
        if self.status.mode == NavMode.MISSION:
            self._start_item()
        return CommandResult(True)

    def _start_item(self) -> None:
        """Start the current item from the current reference: its leg, its target and hold time."""
        item = self.items[self.current]
        self._item_target, self._item_hold, self._arrived_at = None, 0.0, None
        self.nav.leg_end = self.status.now
        self._item_starters[item.kind](item)
        if self._item_target is None:
            self._arrived_at = self.status.now      # reached where it starts: the hold counts from now

    def _start_takeoff(self, item: MissionItem) -> None:
        if self.nav.landed:      # MIS_TAKEOFF_ALT is the lowest takeoff altitude, in a mission too (PX4)
            self.nav.climb_to(max(item.position[2] - self.status.home[2], self.nav.params.takeoff_altitude))
            self._item_target = self.nav.leg_target

    def _start_visit(self, item: MissionItem) -> None:
        """Waypoint, loiter time, loiter unlimited: fly there, stay the hold time once within reach."""
        self.nav.fly_leg(item.position, self._visit_rotation(item), item.duration, self._speed)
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
        return rotation_between(self.nav.current_reference().attitude, level_attitude(yaw))

    def _start_land(self, item: MissionItem) -> None:
        p = np.array([item.position[0], item.position[1], self.nav.current_reference().position[2]])
        self.nav.fly_leg(p, duration=item.duration)

    def _start_delay(self, item: MissionItem) -> None:
        self._item_hold = item.hold

    def _start_change_speed(self, item: MissionItem) -> None:
        if math.isfinite(item.speed) and item.speed != -1.0:          # NaN, -1: no change (MAVLink)
            # Limited as MPC_XY_CRUISE is (PX4 limits a mission's speed to its maximum speed).
            self._speed = min(item.speed, MAX_CRUISE_SPEED) if item.speed > 0 else None

    def _start_set_roi(self, item: MissionItem) -> None:
        """Face the ROI now (a turn in place), and at the end of every later leg."""
        self._roi = np.asarray(item.position, float)
        ref = self.nav.current_reference()
        offset = self._roi[:2] - ref.position[:2]
        if np.linalg.norm(offset) >= ROI_MIN_DISTANCE:
            turn = rotation_between(ref.attitude, level_attitude(math.atan2(offset[1], offset[0])))
            self.nav.fly_leg(ref.position, turn)

    def _start_roi_none(self, item: MissionItem) -> None:
        self._roi = None

    def _start_jump(self, item: MissionItem) -> None:
        """Nothing to fly: the jump itself happens when the item is reached (``_next_item``)."""

    def _within_acceptance(self, estimate: StateEstimate | None) -> bool:
        """Whether the vehicle is within the current item's acceptance (NAV_ACC_RAD horizontally,
        NAV_MC_ALT_RAD vertically), as PX4's MissionBlock::is_mission_item_reached."""
        if self._item_target is None:
            return True
        item = self.items[self.current]
        radius = item.acceptance_radius if item.acceptance_radius > 0 else self.nav.params.acceptance_radius
        p = estimate.position if estimate is not None else self.nav.current_reference().position
        offset = p - self._item_target
        return bool(np.linalg.norm(offset[:2]) <= radius and abs(offset[2]) <= self.nav.params.altitude_acceptance)

    def update(self, estimate: StateEstimate | None) -> None:
        """One tick of the mission: end the leg, note the arrival, reach the item after its hold."""
        for _ in range(INSTANT_ITEMS_PER_TICK):
            item = self.items[self.current]
            now = self.status.now
            leg_done = self.nav.leg_done
            if item.kind == MissionKind.LAND:
                if leg_done and self.nav.on_leg:
                    if self.nav.leg_target[2] > self.status.home[2]:
                        # Above the landing point: now descend (still AUTO.MISSION, as PX4); the
                        # item is reached when the landing is detected.
                        self.nav.descend()
                        return
                    self.item_reached()          # the descent ended without a detected touchdown
                return
            if self._arrived_at is None and self._within_acceptance(estimate):
                self._arrived_at = now
            if leg_done and self.nav.on_leg:
                self.nav.finish_leg()
            if not leg_done or self._arrived_at is None or now - self._arrived_at < self._item_hold - HOLD_EPSILON:
                return
            if not self.item_reached():
                return
            # The next item started: one without a leg nor a hold (speed, jump, ROI) is done this tick.

    def item_reached(self) -> bool:
        """Report the current item reached, then go on; False when the mission ended."""
        seq = self.current
        item = self.items[seq]
        self.status.events.append(("reached", seq))
        if item.kind == MissionKind.RTL:
            self._finish()
            self.nav.land()
            return False
        nxt = self._next_item(seq, item)
        if nxt >= len(self.items):
            self._finish()
            self.status.set_mode(NavMode.LOITER)
            self.status.messages.append("Mission finished, loitering")
            return False
        self.current = nxt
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

    def _finish(self) -> None:
        self._complete = True
        if not self.nav.on_leg or self.nav.leg_done:
            self.nav.finish_leg()

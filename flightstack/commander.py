"""Commander: arming, flight modes, failsafes, and the setpoint source of a served vehicle.

PX4's commander and navigator in one small state machine, with no MAVLink in it: the bridge calls
the command methods (from its own thread; each takes the lock briefly and returns a
:class:`CommandResult` saying why when it refuses), and the loop calls :meth:`update` once per tick.
Maneuvers (takeoff, land, return, reposition, mission legs) are 7th-order rest-to-rest full-pose
segments from the current reference, so the reference never jumps; offboard setpoints are tracked
as given (the controller's error saturation bounds the response to a step).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from .equations import so3_log
from .messages import Reference, StateEstimate
from .setpoint import HeldPreview, ReferencePreview, TrajectoryPreview
from .shaper import SetpointShaper, ShaperLimits
from .trajectory import PoseSegment, PoseTrajectory


class NavMode(enum.Enum):
    MANUAL = "MANUAL"
    POSCTL = "POSCTL"          # hold the current pose (no sticks in SITL)
    OFFBOARD = "OFFBOARD"
    TAKEOFF = "AUTO.TAKEOFF"
    LOITER = "AUTO.LOITER"
    MISSION = "AUTO.MISSION"
    RTL = "AUTO.RTL"
    LAND = "AUTO.LAND"


@dataclass
class CommanderParams:
    """Parameters of the commander, with PX4's names where PX4 has one."""

    takeoff_altitude: float = 2.5          # m      MIS_TAKEOFF_ALT
    climb_speed: float = 1.0               # m/s    MPC_Z_VEL_MAX_UP (peak of the profile)
    land_speed: float = 0.7                # m/s    MPC_LAND_SPEED
    cruise_speed: float = 1.0              # m/s    MPC_XY_CRUISE
    turn_rate: float = 0.5                 # rad/s  peak angular rate of maneuvers
    rtl_altitude: float = 3.0              # m      RTL_RETURN_ALT
    offboard_loss_timeout: float = 1.0     # s      COM_OF_LOSS_T
    offboard_hold_then_land: float = 5.0   # s      hold this long after offboard loss, then land
    disarm_after_land: float = 2.0         # s      COM_DISARM_LAND
    disarm_preflight: float = 10.0         # s      COM_DISARM_PRFLT: armed on the ground, never took off
    max_distance: float = 100.0            # m      GF_MAX_HOR_DIST: setpoints beyond are rejected
    max_altitude: float = 50.0             # m      GF_MAX_VER_DIST
    shaper: ShaperLimits = field(default_factory=ShaperLimits)   # offboard setpoint shaping (MPC_JERK_MAX, ...)


@dataclass(frozen=True)
class CommandResult:
    accepted: bool
    reason: str = ""


@dataclass(frozen=True)
class MissionItem:
    """One mission item in the local frame (ENU, z up).

    kind: "takeoff" (climb to position[2] above the current point), "waypoint" (fly to position,
    turning by ``rotation``), "land" (descend at position[0:2]), "rtl".
    rotation: the turn from the previous item's attitude, a rotation vector in that body frame [rad]
    (so a full turn, as in the paper's maneuver, is expressible). hold: s to stay after arriving.
    duration: s for the leg; 0 picks one from cruise speed and turn rate.
    """

    kind: str
    position: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold: float = 0.0
    duration: float = 0.0


class Commander:
    """Setpoint source of a served vehicle. Thread-safe command methods; ``update`` runs in the loop."""

    period_ticks = 1

    def __init__(self, dt: float, params: CommanderParams | None = None,
                 initial_position: np.ndarray | None = None, initial_attitude: np.ndarray | None = None) -> None:
        self.dt = dt
        self.params = params or CommanderParams()
        self._lock = threading.RLock()
        p0 = np.zeros(3) if initial_position is None else np.asarray(initial_position, float)
        R0 = np.eye(3) if initial_attitude is None else np.asarray(initial_attitude, float)
        self.home = p0.copy()
        self.armed = False
        self._flew_since_arming = False
        self.mode = NavMode.POSCTL
        self.landed = True
        self._landed_since = 0.0
        self._tick = 0
        self._estimate: StateEstimate | None = None
        self._hold = self._rest(p0, R0)
        self._trajectory: PoseTrajectory | None = None
        self._offboard_position: np.ndarray | None = None
        self._offboard_attitude: np.ndarray | None = None
        self._offboard_stamps: list[float] = []
        self._offboard_lost_at: float | None = None
        # Offboard setpoints are steps; the loop tracks them through the jerk-limited shaper.
        self._shaper = SetpointShaper(dt, self.params.shaper)
        self.mission: list[MissionItem] = []
        self.mission_current = 0
        self._leg_end = math.inf
        self.events: list[tuple[str, int]] = []      # ("reached", seq), ("mode", ...): drained by the bridge
        self.messages: list[str] = []                # STATUSTEXT-worthy news, drained by the bridge

    # -- helpers -------------------------------------------------------------------------------
    @staticmethod
    def _rest(p, R) -> Reference:
        z = np.zeros(3)
        return Reference(np.array(p, float), z.copy(), z.copy(), np.array(R, float), z.copy(), z.copy())

    @property
    def now(self) -> float:
        return self._tick * self.dt

    def _current_reference(self) -> Reference:
        if self._trajectory is not None:
            return self._trajectory.sample(self.now)
        if self.mode == NavMode.OFFBOARD and self._offboard_position is not None:
            return self._shaper.current()
        return self._hold

    def _leg(self, position, rotation=None, duration: float = 0.0, speed: float | None = None) -> float:
        """Start a rest-to-rest leg from the current reference; returns its end time [s]."""
        start = self._current_reference()
        p0, R0 = start.position.copy(), start.attitude.copy()
        phi = np.zeros(3) if rotation is None else np.asarray(rotation, float)
        if duration <= 0:
            distance = float(np.linalg.norm(np.asarray(position) - p0))
            # The 7th-order profile peaks at 2.1875 times its mean speed.
            duration = max(1.0, 2.1875 * distance / (speed or self.params.cruise_speed),
                           2.1875 * float(np.linalg.norm(phi)) / self.params.turn_rate)
        seg = PoseSegment(self.now, duration, p0, np.asarray(position, float), R0, phi)
        self._trajectory = PoseTrajectory([seg])
        return self.now + duration

    def _finish_leg(self) -> None:
        ref = self._current_reference()
        self._hold = self._rest(ref.position, ref.attitude)
        self._trajectory = None

    def _set_mode_locked(self, mode: NavMode) -> None:
        if mode != self.mode:
            self.mode = mode
            self.events.append(("mode", 0))

    def _within_envelope(self, p) -> bool:
        p = np.asarray(p, float)
        return bool(np.all(np.isfinite(p)) and np.linalg.norm(p[:2] - self.home[:2]) <= self.params.max_distance
                    and -0.5 <= p[2] - self.home[2] <= self.params.max_altitude)

    # -- commands (any thread) -------------------------------------------------------------------
    def arm(self, estimate_ok: bool = True) -> CommandResult:
        with self._lock:
            if self.armed:
                return CommandResult(True, "already armed")
            if not self.landed:
                return CommandResult(False, "Arming denied: not landed")
            if not estimate_ok or self._estimate is None:
                return CommandResult(False, "Arming denied: no valid state estimate yet")
            if self.mode in (NavMode.MISSION,) and not self.mission:
                return CommandResult(False, "Arming denied: no mission")
            self.armed = True
            self._flew_since_arming = False
            self._landed_since = self.now
            self._hold = self._rest(self._estimate.position, self._estimate.attitude)
            self.messages.append("Armed")
            return CommandResult(True)

    def disarm(self, force: bool = False) -> CommandResult:
        with self._lock:
            if not self.armed:
                return CommandResult(True, "already disarmed")
            if not self.landed and not force:
                return CommandResult(False, "Disarming denied: not landed (use force)")
            self._disarm_locked("Disarmed")
            return CommandResult(True)

    def _disarm_locked(self, message: str) -> None:
        self.armed = False
        self._trajectory = None
        if self._estimate is not None:
            self._hold = self._rest(self._estimate.position, self._estimate.attitude)
        self._set_mode_locked(NavMode.POSCTL)
        self.messages.append(message)

    def set_mode(self, mode: NavMode) -> CommandResult:
        with self._lock:
            if mode == self.mode:
                return CommandResult(True)
            if mode == NavMode.OFFBOARD:
                if not self._offboard_streaming():
                    return CommandResult(False, "Offboard denied: no setpoint stream (send setpoints first, >2 Hz)")
                self._shaper.set_limits(self.params.shaper)
                self._shaper.reset(self._current_reference())     # from the reference tracked so far
                self._trajectory = None
                self._offboard_lost_at = None
                self._set_mode_locked(mode)
                return CommandResult(True)
            if mode == NavMode.TAKEOFF:
                return self.takeoff()
            if mode == NavMode.LAND:
                return self.land()
            if mode == NavMode.RTL:
                return self.rtl()
            if mode == NavMode.MISSION:
                return self.mission_start()
            if mode in (NavMode.LOITER, NavMode.POSCTL, NavMode.MANUAL):
                self._finish_leg()
                self._set_mode_locked(mode)
                return CommandResult(True)
            return CommandResult(False, f"mode {mode.value} not supported")

    def takeoff(self, altitude: float | None = None) -> CommandResult:
        with self._lock:
            if not self.armed:
                return CommandResult(False, "Takeoff denied: disarmed")
            if not self.landed:
                return CommandResult(False, "Takeoff denied: already flying")
            alt = self.params.takeoff_altitude if altitude is None or not math.isfinite(altitude) else altitude
            if not 0.5 <= alt <= self.params.max_altitude:
                return CommandResult(False, f"Takeoff denied: altitude {alt:.1f} m outside 0.5..{self.params.max_altitude} m")
            p = self._current_reference().position.copy()
            p[2] = self.home[2] + alt
            self._leg_end = self._leg(p, speed=self.params.climb_speed)
            self._set_mode_locked(NavMode.TAKEOFF)
            return CommandResult(True)

    def land(self) -> CommandResult:
        with self._lock:
            if not self.armed:
                return CommandResult(False, "Land denied: disarmed")
            if self.landed:
                return CommandResult(True, "already landed")
            p = self._current_reference().position.copy()
            p[2] = self.home[2] - 0.3       # aim below the ground so that contact, not the profile, ends it
            self._leg_end = self._leg(p, speed=self.params.land_speed)
            self._set_mode_locked(NavMode.LAND)
            return CommandResult(True)

    def rtl(self) -> CommandResult:
        with self._lock:
            if not self.armed or self.landed:
                return CommandResult(False, "Return denied: not flying")
            p = self.home.copy()
            p[2] += self.params.rtl_altitude
            self._leg_end = self._leg(p)
            self._set_mode_locked(NavMode.RTL)
            return CommandResult(True)

    def reposition(self, position: np.ndarray, rotation: np.ndarray | None = None) -> CommandResult:
        with self._lock:
            if not self.armed or self.landed:
                return CommandResult(False, "Reposition denied: not flying")
            if not self._within_envelope(position):
                return CommandResult(False, "Reposition denied: target outside the flight envelope")
            self._leg_end = self._leg(position, rotation)
            self._set_mode_locked(NavMode.LOITER)
            return CommandResult(True)

    def set_mission(self, items: list[MissionItem]) -> CommandResult:
        with self._lock:
            for i, item in enumerate(items):
                if item.kind not in ("takeoff", "waypoint", "land", "rtl"):
                    return CommandResult(False, f"Mission rejected: item {i} kind {item.kind!r}")
                if item.kind == "waypoint" and not self._within_envelope(item.position):
                    return CommandResult(False, f"Mission rejected: item {i} outside the flight envelope")
            if self.mode == NavMode.MISSION and self.armed:
                return CommandResult(False, "Mission rejected: a mission is being flown")
            self.mission = list(items)
            self.mission_current = 0
            return CommandResult(True)

    def mission_start(self, first: int = 0) -> CommandResult:
        with self._lock:
            if not self.mission:
                return CommandResult(False, "Mission denied: no mission uploaded")
            if not self.armed:
                return CommandResult(False, "Mission denied: disarmed")
            if not 0 <= first < len(self.mission):
                return CommandResult(False, f"Mission denied: no item {first}")
            self.mission_current = first
            self._set_mode_locked(NavMode.MISSION)
            self._start_item_locked()
            return CommandResult(True)

    def set_mission_current(self, seq: int) -> CommandResult:
        """Make item seq the current one (restarting it if a mission is being flown)."""
        with self._lock:
            if not 0 <= seq < len(self.mission):
                return CommandResult(False, f"no mission item {seq}")
            self.mission_current = seq
            if self.mode == NavMode.MISSION:
                self._start_item_locked()
            return CommandResult(True)

    def offboard_setpoint(self, position: np.ndarray | None = None, attitude: np.ndarray | None = None) -> CommandResult:
        """A 6-DoF offboard setpoint: position (3,) ENU [m] and/or attitude (3, 3) (None: keep)."""
        with self._lock:
            if position is not None:
                position = np.asarray(position, float)
                if not self._within_envelope(position):
                    return CommandResult(False, "Offboard setpoint rejected: outside the flight envelope")
            if attitude is not None and not np.all(np.isfinite(attitude)):
                return CommandResult(False, "Offboard setpoint rejected: attitude not finite")
            ref = self._current_reference()
            if position is not None:
                self._offboard_position = position
            elif self._offboard_position is None:
                self._offboard_position = ref.position.copy()
            if attitude is not None:
                self._offboard_attitude = np.asarray(attitude, float)
            elif self._offboard_attitude is None:
                self._offboard_attitude = ref.attitude.copy()
            self._offboard_stamps.append(self.now)
            self._offboard_stamps = self._offboard_stamps[-20:]
            if self.mode == NavMode.OFFBOARD:
                self._offboard_lost_at = None
            return CommandResult(True)

    def set_shaper_limits(self, **changes) -> None:
        """Change offboard shaping limits (ShaperLimits fields); they apply from the next tick."""
        with self._lock:
            self.params.shaper = dataclasses.replace(self.params.shaper, **changes)
            self._shaper.set_limits(self.params.shaper)

    def _offboard_streaming(self) -> bool:
        recent = [t for t in self._offboard_stamps if self.now - t <= 1.0]
        return len(recent) >= 2 and self.now - recent[-1] <= self.params.offboard_loss_timeout

    def _offboard_reference(self) -> Reference:
        """Where offboard flight is now: the shaped reference, at rest (a hold after a loss)."""
        shaped = self._shaper.current()
        return self._rest(shaped.position, shaped.attitude)

    # -- mission execution ---------------------------------------------------------------------
    def _start_item_locked(self) -> None:
        item = self.mission[self.mission_current]
        if item.kind == "takeoff":
            if self.landed:
                p = self._current_reference().position.copy()
                p[2] = self.home[2] + (item.position[2] if item.position[2] > 0 else self.params.takeoff_altitude)
                self._leg_end = self._leg(p, speed=self.params.climb_speed) + item.hold
            else:
                self._leg_end = self.now
        elif item.kind == "waypoint":
            self._leg_end = self._leg(item.position, item.rotation, item.duration) + item.hold
        elif item.kind == "land":
            p = np.array([item.position[0], item.position[1], self._current_reference().position[2]])
            self._leg_end = self._leg(p, duration=item.duration)
        elif item.kind == "rtl":
            p = self.home.copy()
            p[2] += self.params.rtl_altitude
            self._leg_end = self._leg(p)

    def _advance_mission_locked(self) -> None:
        item = self.mission[self.mission_current]
        if item.kind == "land" and self._trajectory is not None and self._trajectory.segments[0].position_end[2] > self.home[2]:
            # Above the landing point: now descend (still in AUTO.MISSION, as PX4); the item is
            # reached when the landing is detected.
            p = self._current_reference().position.copy()
            p[2] = self.home[2] - 0.3
            self._leg_end = self._leg(p, speed=self.params.land_speed)
            return
        self.events.append(("reached", self.mission_current))
        if item.kind == "rtl":
            self.land()
            return
        if self.mission_current + 1 < len(self.mission):
            self.mission_current += 1
            self._start_item_locked()
        else:
            self._finish_leg()
            self._set_mode_locked(NavMode.LOITER)
            self.messages.append("Mission finished, loitering")

    # -- loop side -----------------------------------------------------------------------------
    def update(self, tick: int, estimate: StateEstimate | None = None) -> Reference:
        """The reference for this tick. Runs the state machine: landing detection, auto-disarm,
        leg completion, offboard-loss failsafe."""
        with self._lock:
            self._tick = tick
            if estimate is not None:
                self._estimate = estimate
                self._detect_landing(estimate)
            if not self.armed:
                if estimate is not None:
                    self._hold = self._rest(estimate.position, estimate.attitude)
                ref = self._hold
                return Reference(ref.position, ref.velocity, ref.acceleration, ref.attitude,
                                 ref.angular_velocity, ref.angular_acceleration, idle=True)
            if self.mode == NavMode.OFFBOARD and not self._offboard_streaming():
                if self._offboard_lost_at is None:
                    self._offboard_lost_at = self.now
                    self._hold = self._offboard_reference() if self._offboard_position is not None else self._hold
                    self._set_mode_locked(NavMode.LOITER)
                    self.messages.append("Failsafe: offboard setpoints lost, holding")
            if (self.mode == NavMode.LOITER and self._offboard_lost_at is not None
                    and self.now - self._offboard_lost_at >= self.params.offboard_hold_then_land):
                self._offboard_lost_at = None
                self.messages.append("Failsafe: no offboard setpoints, landing")
                self.land()
            if self._trajectory is not None and self.now >= self._leg_end and self.mode != NavMode.LAND:
                if self.mode == NavMode.MISSION:
                    self._advance_mission_locked()
                elif self.mode == NavMode.RTL:
                    self.land()
                else:
                    self._finish_leg()
                    if self.mode == NavMode.TAKEOFF:
                        self._set_mode_locked(NavMode.LOITER)
            if self.mode == NavMode.OFFBOARD and self._offboard_position is not None:
                self._shaper.set_target(self._offboard_position, self._offboard_attitude)
                self._shaper.step()
            ref = self._current_reference()
            # On the ground the motors idle until the reference asks to climb (takeoff, a mission,
            # an offboard setpoint above the ground): no thrust pushing into the ground.
            height = estimate.position[2] if estimate is not None else self.home[2]
            idle = self.landed and ref.position[2] <= height + 0.02
            return Reference(ref.position, ref.velocity, ref.acceleration, ref.attitude,
                             ref.angular_velocity, ref.angular_acceleration, idle=idle)

    def _detect_landing(self, estimate: StateEstimate) -> None:
        on_ground = estimate.position[2] - self.home[2] <= 0.03 and np.linalg.norm(estimate.velocity) < 0.2
        if on_ground and not self.landed:
            descending = self.mode == NavMode.LAND or (self._trajectory is not None and
                                                      self._trajectory.sample(self.now).velocity[2] <= 0)
            if descending or not self.armed:
                self.landed = True
                self._landed_since = self.now
                self._trajectory = None
                self._hold = self._rest(estimate.position, estimate.attitude)
                self.messages.append("Landing detected")
                if self.mode == NavMode.MISSION:
                    self.events.append(("reached", self.mission_current))
                    self._set_mode_locked(NavMode.LOITER)
        elif not on_ground and self.landed and estimate.position[2] - self.home[2] > 0.1:
            self.landed = False
            self._flew_since_arming = self.armed
        delay = self.params.disarm_after_land if self._flew_since_arming else self.params.disarm_preflight
        if self.armed and self.landed and self.mode in (NavMode.LAND, NavMode.LOITER, NavMode.POSCTL) \
                and self.now - self._landed_since >= delay:
            self._disarm_locked("Auto-disarmed after landing" if self._flew_since_arming else "Auto-disarmed: no takeoff")

    def preview_source(self, tick: int) -> ReferencePreview:
        """For the planner: the active leg (trajectories are immutable), the offboard shaper's
        future (a copy of its state run forward), else the held pose."""
        with self._lock:
            if self._trajectory is not None:
                return TrajectoryPreview(self._trajectory, self.dt)
            if self.mode == NavMode.OFFBOARD and self._offboard_position is not None:
                return self._shaper.preview()
            return HeldPreview.of(self._current_reference())

    def drain(self) -> tuple[list, list]:
        """Events and messages since the last call (for the bridge)."""
        with self._lock:
            events, messages = self.events, self.messages
            self.events, self.messages = [], []
        return events, messages


def rotation_between(R_from: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """Rotation vector phi (body frame of R_from) with R_to = R_from Exp(phi), |phi| <= pi."""
    return so3_log(R_from.T @ R_to)


__all__ = ["NavMode", "CommanderParams", "CommandResult", "MissionItem", "Commander", "rotation_between"]

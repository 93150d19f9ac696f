"""Navigator: maneuvers, missions and offboard setpoints -> the reference (PX4's navigator, no I/O).

Maneuvers (takeoff, land, return, reposition, mission legs) are 7th-order rest-to-rest full-pose
segments from the current reference, so the reference never jumps; offboard setpoints are steps,
tracked through the jerk-limited :class:`~flightstack.setpoint.shaper.SetpointShaper`. The navigator has no
lock: the commander calls it under its own. Command methods return a :class:`CommandResult`
saying why when they refuse. Missions are :class:`~flightstack.navigation.mission.Mission`, which
flies its items through the navigator's legs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from flightstack.messages import Reference, StateEstimate
from flightstack.setpoint.sources import HeldPreview, ReferencePreview, TrajectoryPreview
from flightstack.setpoint.shaper import SetpointShaper
from flightstack.setpoint.trajectory import PROFILE_PEAK_TO_MEAN, PoseSegment, PoseTrajectory
from flightstack.navigation.land_detector import LandDetector
from flightstack.navigation.offboard import AngularSetpoint, AxisMode, LinearSetpoint, OffboardSetpoint
from flightstack.navigation.mission import Mission
from flightstack.navigation.params import CommanderParams
from flightstack.navigation.poses import rest
from flightstack.navigation.status import CommandResult, NavMode, VehicleStatus

MIN_LEG_DURATION = 1.0             # s   shortest leg, so that tiny moves are not violent
LAND_TARGET_DEPTH = 0.3            # m   a landing aims below the ground so that contact, not the profile, ends it
TAKEOFF_COMPLAIN_MARGIN = 0.1      # m   a takeoff altitude this much below MIS_TAKEOFF_ALT is warned about (PX4)
MIN_ENVELOPE_HEIGHT = -0.5         # m   lowest accepted setpoint height relative to home
STREAM_WINDOW = 1.0                # s   setpoints within this window count towards a stream
STREAM_MIN_SETPOINTS = 2           # a stream is at least this many setpoints in the window (> 2 Hz)
STREAM_STAMPS_KEPT = 20            # setpoint stamps kept (more than a window's worth at any rate that matters)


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
        self.leg_end = math.inf                # s: when the active leg (and its hold) ends
        self.mission = Mission(self)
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
    def leg_done(self) -> bool:
        """Whether the active leg (and its hold) has ended."""
        return self.status.now >= self.leg_end

    @property
    def leg_target(self) -> np.ndarray:
        """Where the active leg ends (ENU [m]); only while ``on_leg``."""
        return self._trajectory.segments[0].position_end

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
        if self.status.mode == NavMode.MISSION and self.mission.landing:
            self.leg_end = self.status.now
            self.mission.item_reached()

    # -- maneuvers -------------------------------------------------------------------------------
    def fly_leg(self, position: Any, rotation: Any = None, duration: float = 0.0, speed: float | None = None,
                hold: float = 0.0) -> None:
        """Start a rest-to-rest leg from the current reference, ending (``leg_end``) ``hold`` s after it arrives."""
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
        self.leg_end = now + duration + hold

    def climb_to(self, altitude: float, hold: float = 0.0) -> None:
        """A vertical leg to ``altitude`` [m] above home at the climb speed, then ``hold`` s."""
        p = self.current_reference().position.copy()
        p[2] = self.status.home[2] + altitude
        self.fly_leg(p, speed=self.params.climb_speed, hold=hold)

    def descend(self) -> None:
        """A vertical leg down through the ground at the landing speed."""
        p = self.current_reference().position.copy()
        p[2] = self.status.home[2] - LAND_TARGET_DEPTH
        self.fly_leg(p, speed=self.params.land_speed)

    def return_home(self) -> None:
        p = self.status.home.copy()
        p[2] += self.params.rtl_altitude
        self.fly_leg(p)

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
        self.climb_to(alt)
        self.status.set_mode(NavMode.TAKEOFF)
        if not asked or altitude < minimum - TAKEOFF_COMPLAIN_MARGIN:
            return CommandResult(True, f"Using minimum takeoff altitude: {minimum:.2f} m", warning=asked)
        return CommandResult(True)

    def land(self) -> CommandResult:
        if not self.status.armed:
            return CommandResult(False, "Land denied: disarmed")
        if self.landed:
            return CommandResult(True, "already landed")
        self.descend()
        self.status.set_mode(NavMode.LAND)
        return CommandResult(True)

    def rtl(self) -> CommandResult:
        if not self.status.armed or self.landed:
            return CommandResult(False, "Return denied: not flying")
        self.return_home()
        self.status.set_mode(NavMode.RTL)
        return CommandResult(True)

    def reposition(self, position: np.ndarray, rotation: np.ndarray | None = None) -> CommandResult:
        if not self.status.armed or self.landed:
            return CommandResult(False, "Reposition denied: not flying")
        if not self.within_envelope(position):
            return CommandResult(False, "Reposition denied: target outside the flight envelope")
        self.fly_leg(position, rotation)
        self.status.set_mode(NavMode.LOITER)
        return CommandResult(True)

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
        if mode == NavMode.MISSION and self.mission.items:
            self.mission.update(estimate)
        elif self._trajectory is not None and self.status.now >= self.leg_end and mode != NavMode.LAND:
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


__all__ = ["Navigator"]

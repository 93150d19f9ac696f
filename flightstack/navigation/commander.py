"""Commander: arming, flight modes and failsafes of a served vehicle (PX4's commander, no I/O).

:class:`Commander` is also the facade of the navigation modules: it owns the
:class:`~.navigator.Navigator` (missions, maneuvers, offboard setpoints) and the
:class:`~.land_detector.LandDetector`, and one lock for all three. The bridge calls the command
methods from its own thread (each takes the lock briefly and returns a :class:`CommandResult`
saying why when it refuses) while the loop calls :meth:`Commander.update` once per tick.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import numpy as np

from flightstack.messages import Reference, StateEstimate
from flightstack.params import ParamBinding, ParamError, default
from flightstack.setpoint.sources import ReferencePreview
from flightstack.navigation.land_detector import LandDetector, LandingChange
from flightstack.navigation.mission import Mission, MissionItem
from flightstack.navigation.navigator import Navigator
from flightstack.navigation.offboard import OffboardSetpoint
from flightstack.navigation.params import COMMANDER_PARAM_FIELDS, SHAPER_PARAM_FIELDS, CommanderParams
from flightstack.navigation.status import CommandResult, DataLinkLossAction, NavMode, VehicleStatus

# On the ground the motors idle until the reference climbs more than this above the estimate [m]:
# no thrust pushing into the ground.
IDLE_CLIMB_MARGIN = 0.02
# Modes in which a vehicle on the ground is disarmed after COM_DISARM_LAND / COM_DISARM_PRFLT.
AUTO_DISARM_MODES = (NavMode.LAND, NavMode.LOITER, NavMode.POSCTL)
# Modes that only hold the current reference: switching to them ends any leg.
HOLD_MODES = (NavMode.LOITER, NavMode.POSCTL, NavMode.MANUAL)
#: The answer to a failure injection while SYS_FAILURE_EN is 0 (PX4 denies it, and says so).
FAILURE_INJECTION_DISABLED = "Failure injection disabled (SYS_FAILURE_EN 0)"


def _part_attribute(part: str, name: str, writable: bool = False) -> property:
    """The attribute ``name`` of the part ``part`` (status, navigator, land_detector, the mission), as the
    facade's own: one place holds each piece of state, and the old attribute names keep working."""
    def get(self: Commander) -> Any:
        return getattr(getattr(self, part), name)

    def put(self: Commander, value: Any) -> None:
        setattr(getattr(self, part), name, value)

    return property(get, put if writable else None, doc=f"{part}.{name}")


class Commander:
    """Setpoint source of a served vehicle. Thread-safe command methods; ``update`` runs in the loop."""

    period_ticks = 1

    def __init__(self, dt: float, params: CommanderParams | None = None,
                 initial_position: np.ndarray | None = None, initial_attitude: np.ndarray | None = None) -> None:
        self.dt = dt
        self.params = params or CommanderParams()
        self._lock = threading.RLock()
        p0 = np.zeros(3) if initial_position is None else np.asarray(initial_position, float)
        self.status = VehicleStatus(dt, p0.copy())
        self.land_detector = LandDetector(self.params.land_detector)
        self.navigator = Navigator(self.status, self.params, self.land_detector, initial_attitude)
        self._flew_since_arming = False
        self._landed_since = 0.0          # s: start of the time on the ground that auto-disarm counts
        self._estimate: StateEstimate | None = None
        self._offboard_lost_at: float | None = None
        self._gcs_seen_at: float | None = None      # s: the last GCS heartbeat (None: no GCS seen yet)
        self._gcs_lost = False
        self._datalink_actions = {
            DataLinkLossAction.DISABLED: lambda: None,
            DataLinkLossAction.HOLD: lambda: self.set_mode(NavMode.LOITER),
            DataLinkLossAction.RTL: self.navigator.rtl,
            DataLinkLossAction.LAND: self.navigator.land,
            DataLinkLossAction.DISARM: lambda: self._disarm_locked("Failsafe: disarmed"),
            DataLinkLossAction.TERMINATE: lambda: self._disarm_locked("Failsafe: flight termination"),
        }
        # --- motor failures (MAV_CMD_INJECT_FAILURE, PX4's commander FailureInjector) ---
        self.failure_injection_enabled = bool(default("SYS_FAILURE_EN"))   # SYS_FAILURE_EN
        self.motor_count = 0                     # rotors an injection may name (set by the vehicle)
        self._failure_requests: list[tuple[int, bool]] = []    # (motor 0-based, restore), for the loop

    # -- the parts' state, as the attributes the bridge, the server and the tests read ---------
    home = _part_attribute("status", "home")
    mode = _part_attribute("status", "mode")
    now = _part_attribute("status", "now")
    events = _part_attribute("status", "events")
    messages = _part_attribute("status", "messages")
    armed = _part_attribute("status", "armed", writable=True)
    _tick = _part_attribute("status", "tick", writable=True)
    landed = _part_attribute("land_detector", "landed", writable=True)
    mission = _part_attribute("_mission", "items")
    mission_current = _part_attribute("_mission", "current")
    mission_state = _part_attribute("_mission", "state")

    @property
    def _mission(self) -> Mission:
        return self.navigator.mission

    def _current_reference(self) -> Reference:
        return self.navigator.current_reference()

    # -- boot (any thread) -----------------------------------------------------------------------
    @property
    def booting(self) -> str | None:
        """Why the vehicle cannot arm yet (its kernels are loading), None once it can."""
        return self.status.booting

    def set_booting(self, reason: str | None) -> None:
        """While ``reason`` is set, arming is denied with it (the server's boot says how far it is)."""
        with self._lock:
            self.status.booting = reason

    # -- arming (any thread) ---------------------------------------------------------------------
    def arm(self, estimate_ok: bool = True) -> CommandResult:
        with self._lock:
            if self.armed:
                return CommandResult(True, "already armed")
            if self.status.booting is not None:
                return CommandResult(False, f"Arming denied: {self.status.booting}")
            if not self.landed:
                return CommandResult(False, "Arming denied: not landed")
            if not estimate_ok or self._estimate is None:
                return CommandResult(False, "Arming denied: no valid state estimate yet")
            if self.mode == NavMode.MISSION and not self.mission:
                return CommandResult(False, "Arming denied: no mission")
            self.status.armed = True
            self._flew_since_arming = False
            self._landed_since = self.now
            self.navigator.hold_at(self._estimate)
            self.status.messages.append("Armed")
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
        self.status.armed = False
        self.navigator.stop(self._estimate)
        self.status.set_mode(NavMode.POSCTL)
        self.status.messages.append(message)

    # -- modes (any thread) ----------------------------------------------------------------------
    def set_mode(self, mode: NavMode) -> CommandResult:
        with self._lock:
            if mode == self.mode:
                return CommandResult(True)
            if mode == NavMode.OFFBOARD:
                if not self.navigator.offboard_streaming():
                    return CommandResult(False, "Offboard denied: no setpoint stream (send setpoints first, >2 Hz)")
                self.navigator.start_offboard()
                self._offboard_lost_at = None
                self.status.set_mode(mode)
                return CommandResult(True)
            if mode == NavMode.TAKEOFF:
                return self.takeoff()
            if mode == NavMode.LAND:
                return self.land()
            if mode == NavMode.RTL:
                return self.rtl()
            if mode == NavMode.MISSION:
                return self.mission_start()
            if mode in HOLD_MODES:
                self.navigator.finish_leg()
                self.status.set_mode(mode)
                return CommandResult(True)
            return CommandResult(False, f"mode {mode.value} not supported")

    # -- navigator commands (any thread): under the one lock -------------------------------------
    def takeoff(self, altitude: float | None = None) -> CommandResult:
        with self._lock:
            return self.navigator.takeoff(altitude)

    def land(self) -> CommandResult:
        with self._lock:
            return self.navigator.land()

    def rtl(self) -> CommandResult:
        with self._lock:
            return self.navigator.rtl()

    def reposition(self, position: np.ndarray, rotation: np.ndarray | None = None) -> CommandResult:
        with self._lock:
            return self.navigator.reposition(position, rotation)

    def set_mission(self, items: list[MissionItem]) -> CommandResult:
        with self._lock:
            return self.navigator.mission.upload(items)

    def mission_start(self, first: int | None = None) -> CommandResult:
        """Fly the mission from item ``first`` (None: continue a paused mission, else from 0)."""
        with self._lock:
            return self.navigator.mission.start(first)

    def set_mission_current(self, seq: int) -> CommandResult:
        """Make item seq the current one (restarting it if a mission is being flown)."""
        with self._lock:
            return self.navigator.mission.set_current(seq)

    def offboard_setpoint(self, position: np.ndarray | None = None, attitude: np.ndarray | None = None) -> CommandResult:
        """A 6-DoF offboard setpoint: position (3,) ENU [m] and/or attitude (3, 3) (None: keep)."""
        with self._lock:
            result = self.navigator.offboard_setpoint(position, attitude)
            if result.accepted and self.mode == NavMode.OFFBOARD:
                self._offboard_lost_at = None        # the stream is back: the failsafe stands down
            return result

    def gcs_heartbeat(self) -> None:
        """A ground station's HEARTBEAT arrived (the bridge calls this): the data link is alive."""
        with self._lock:
            self._gcs_seen_at = self.now
            if self._gcs_lost:
                self._gcs_lost = False
                self.status.messages.append("Data link regained")

    def within_envelope(self, position: np.ndarray) -> bool:
        """Whether ``position`` (3,) ENU [m] is inside the flight envelope (GF_MAX_HOR_DIST, GF_MAX_VER_DIST)."""
        with self._lock:
            return self.navigator.within_envelope(position)

    @property
    def gcs_lost(self) -> bool:
        """Whether the GCS link is lost (no heartbeat for COM_DL_LOSS_T after one was seen)."""
        return self._gcs_lost

    def offboard_target(self, setpoint: OffboardSetpoint) -> CommandResult:
        """Any offboard setpoint (position, velocity, acceleration, attitude, rates, wrench)."""
        with self._lock:
            result = self.navigator.offboard_target(setpoint)
            if result.accepted and self.mode == NavMode.OFFBOARD:
                self._offboard_lost_at = None
            return result

    def set_shaper_limits(self, **changes: float) -> None:
        """Change offboard shaping limits (ShaperLimits fields); they apply from the next tick."""
        with self._lock:
            self.navigator.set_shaper_limits(**changes)

    # -- parameters (the bridge thread) -------------------------------------------------------------
    def param_bindings(self) -> list[ParamBinding]:
        """The commander's, navigator's, shaper's and land detector's parameters (COM_*, NAV_*, MIS_*,
        MPC_*, RTL_*, GF_*, SHP_*, LNDMC_*, SYS_FAILURE_EN): values in ``params``, set under the lock."""
        cp = self.params

        def field(name: str, attr: str) -> ParamBinding:
            return ParamBinding(name, lambda: float(getattr(cp, attr)), lambda v: setattr(cp, attr, float(v)))

        def shaper(name: str, attr: str) -> ParamBinding:
            return ParamBinding(name, lambda: float(getattr(cp.shaper, attr)),
                                lambda v: self.set_shaper_limits(**{attr: float(v)}))

        def land(name: str, attr: str) -> ParamBinding:
            return ParamBinding(name, lambda: float(getattr(cp.land_detector, attr)),
                                lambda v: self._set_land_threshold(attr, float(v)))

        return [*(field(name, attr) for name, attr in COMMANDER_PARAM_FIELDS.items()),
                *(shaper(name, attr) for name, attr in SHAPER_PARAM_FIELDS.items()),
                ParamBinding("MPC_Z_VEL_MAX_UP", lambda: float(cp.climb_speed), self._set_climb_speed),
                ParamBinding("NAV_DLL_ACT", lambda: float(cp.datalink_loss_action), self._set_datalink_loss_action),
                land("LNDMC_GND_HGT", "max_ground_height"), land("LNDMC_GND_SPD", "max_ground_speed"),
                land("LNDMC_TKO_HGT", "takeoff_height"),
                ParamBinding("SYS_FAILURE_EN", lambda: float(self.failure_injection_enabled),
                             lambda v: setattr(self, "failure_injection_enabled", bool(int(v))))]

    def _set_climb_speed(self, value: float) -> None:
        """MPC_Z_VEL_MAX_UP: the legs' climb speed and the offboard shaper's upward speed limit."""
        self.params.climb_speed = float(value)
        self.set_shaper_limits(z_vel_max_up=float(value))

    def _set_land_threshold(self, attr: str, value: float) -> None:
        """A land-detector threshold; the take-off height must stay above the ground height."""
        thresholds = self.params.land_detector
        changed = dataclasses.replace(thresholds, **{attr: value})
        if changed.takeoff_height <= changed.max_ground_height:
            raise ParamError(f"LNDMC_TKO_HGT ({changed.takeoff_height:g} m) must stay above "
                             f"LNDMC_GND_HGT ({changed.max_ground_height:g} m)")
        setattr(thresholds, attr, value)

    def _set_datalink_loss_action(self, value: float) -> None:
        try:
            self.params.datalink_loss_action = int(DataLinkLossAction(int(value)))
        except ValueError:
            raise ParamError(f"NAV_DLL_ACT: {int(value)} is not an action (0, 1, 2, 3, 5, 6)") from None

    # -- motor failures (any thread; the SITL loop applies the requests at a tick boundary) -------
    def inject_motor_failure(self, instance: int, restore: bool) -> CommandResult:
        """Motor ``instance`` (1-based; 0 all) off, or working again (``restore``), if failure
        injection is enabled (SYS_FAILURE_EN); PX4 denies it otherwise."""
        with self._lock:
            if not self.failure_injection_enabled:
                return CommandResult(False, FAILURE_INJECTION_DISABLED)
            if not 0 <= instance <= self.motor_count:
                return CommandResult(False, f"Failure injection: motor {instance} not in 1..{self.motor_count} (0: all)")
            motors = range(self.motor_count) if instance == 0 else (instance - 1,)
            self._failure_requests.extend((m, restore) for m in motors)
            which = "all motors" if instance == 0 else f"motor {instance}"
            return CommandResult(True, f"Failure injection: {which} {'ok' if restore else 'off'}", warning=not restore)

    def take_failure_requests(self) -> list[tuple[int, bool]]:
        """The accepted injections since the last call, as (motor 0-based, restore)."""
        with self._lock:
            requests, self._failure_requests = self._failure_requests, []
        return requests

    def report(self, text: str) -> None:
        """A message from another part of the flight stack (STATUSTEXT through the bridge)."""
        with self._lock:
            self.status.messages.append(text)

    def emergency_land(self, tick: int, reason: str) -> None:
        """The wrench is not achievable (flightstack.health.failures, which reported ``reason``): land where
        the vehicle is."""
        with self._lock:
            if self.armed and not self.landed:
                self.navigator.land()

    # -- loop side -----------------------------------------------------------------------------
    def update(self, tick: int, estimate: StateEstimate | None = None) -> Reference:
        """The reference for this tick. Runs the state machine: landing detection, auto-disarm,
        leg completion, offboard-loss failsafe."""
        with self._lock:
            self.status.tick = tick
            if estimate is not None:
                self._estimate = estimate
                self._detect_landing(estimate)
            nav = self.navigator
            if not self.armed:
                if estimate is not None:
                    nav.hold_at(estimate)
                ref = nav.held       # disarmed, even in OFFBOARD: rest where the vehicle is
                return Reference(ref.position, ref.velocity, ref.acceleration, ref.attitude,
                                 ref.angular_velocity, ref.angular_acceleration, idle=True)
            self._offboard_failsafe()
            self._datalink_failsafe()
            ref = nav.update(estimate)
            height = estimate.position[2] if estimate is not None else self.home[2]
            idle = self.landed and ref.position[2] <= height + IDLE_CLIMB_MARGIN and ref.force_body is None
            return Reference(ref.position, ref.velocity, ref.acceleration, ref.attitude,
                             ref.angular_velocity, ref.angular_acceleration, idle, ref.force_body, ref.torque_body)

    def _offboard_failsafe(self) -> None:
        """Offboard setpoints lost for COM_OF_LOSS_T: hold (LOITER); still lost after
        COM_OBL_LAND_T more: land."""
        now = self.now
        if self.mode == NavMode.OFFBOARD and not self.navigator.offboard_streaming():
            if self._offboard_lost_at is None:
                self._offboard_lost_at = now
                self.navigator.hold_offboard()
                self.status.set_mode(NavMode.LOITER)
                self.status.messages.append("Failsafe: offboard setpoints lost, holding")
        if (self.mode == NavMode.LOITER and self._offboard_lost_at is not None
                and now - self._offboard_lost_at >= self.params.offboard_hold_then_land):
            self._offboard_lost_at = None
            self.status.messages.append("Failsafe: no offboard setpoints, landing")
            self.navigator.land()

    def _datalink_failsafe(self) -> None:
        """No GCS heartbeat for COM_DL_LOSS_T while armed, once a GCS was seen: NAV_DLL_ACT, once per
        loss (PX4's commander: the link's return does not undo the action)."""
        if self._gcs_seen_at is None or self._gcs_lost:
            return
        if self.now - self._gcs_seen_at < self.params.datalink_loss_timeout:
            return
        self._gcs_lost = True
        action = DataLinkLossAction(int(self.params.datalink_loss_action))
        self.status.messages.append(f"Failsafe: data link lost, action {action.name.lower()}")
        self._datalink_actions[action]()

    def _detect_landing(self, estimate: StateEstimate) -> None:
        height = estimate.position[2] - self.home[2]
        # A touchdown counts when the vehicle is meant to come down (or cannot fly: disarmed).
        change = self.land_detector.update(
            height, float(np.linalg.norm(estimate.velocity)),
            lambda: self.mode == NavMode.LAND or self.navigator.leg_descending() or not self.armed)
        if change == LandingChange.LANDED:
            self._landed_since = self.now
            self.status.messages.append("Landing detected")
            self.navigator.touch_down(estimate)
        elif change == LandingChange.TOOK_OFF:
            self._flew_since_arming = self.armed
        delay = self.params.disarm_after_land if self._flew_since_arming else self.params.disarm_preflight
        if self.armed and self.landed and self.mode in AUTO_DISARM_MODES and self.now - self._landed_since >= delay:
            self._disarm_locked("Auto-disarmed after landing" if self._flew_since_arming else "Auto-disarmed: no takeoff")

    def preview_source(self, tick: int) -> ReferencePreview:
        """For the planner: the reference the navigator will produce from ``tick`` on."""
        with self._lock:
            return self.navigator.preview_source()

    def drain(self) -> tuple[list, list]:
        """Events and messages since the last call (for the bridge)."""
        with self._lock:
            status = self.status
            events, messages = status.events, status.messages
            status.events, status.messages = [], []
        return events, messages


__all__ = ["Commander"]

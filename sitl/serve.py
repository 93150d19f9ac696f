"""``python -m sitl serve``: the simulated vehicle on MAVLink, for any ground station.

Plant (with ground contact) + flight stack (commander as setpoint source, MBNO or CiLQR) in a
500 Hz loop paced by the wall clock (``speed`` > 1 runs faster than real time, still paced), and the
MAVLink bridge in its own thread. The vehicle starts disarmed, resting on the ground at home.
Memory stays flat over hours: nothing is logged per tick except the .tlog, which streams to disk.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np

from flightstack import rhno
from flightstack.commander import Commander, CommanderParams
from flightstack.estimation import EkfEstimator
from flightstack.messages import TelemetrySnapshot
from flightstack.planner import CiLQRPlanner, PlannerSettings
from flightstack.allocation import MBNOAllocator
from flightstack.runtime import FlightStack, RealTimeClock, become_loop_thread, freeze_heap, warm_up
from flightstack.vehicle import VehicleParams
from mavlink_bridge.bridge import LinkConfig, MavlinkBridge
from mavlink_bridge.process import BridgeProcess
from mavlink_bridge.params import MAV_PARAM_TYPE_INT32 as INT32
from mavlink_bridge.params import MAV_PARAM_TYPE_REAL32 as REAL32
from mavlink_bridge.params import Param, ParamTable
from mavlink_bridge.signing import Signing, SigningKeyError, load_key_file

from .loop import SimulationLoop
from .plant import Plant, PlantState
from .runner import ESTIMATORS
from .sensors import SensorSpec, SensorSuite, ekf_params, load_sensor_spec
from .wind import WindField, WindSpec, load_drag

ALLOCATOR_NAMES = ("mbno", "cilqr")
#: Where the MAVLink bridge runs: a thread of this process, or a process of its own (its Python
#: then never holds the loop's GIL; see mavlink_bridge/process.py).
BRIDGE_KINDS = {"thread": MavlinkBridge, "process": BridgeProcess}


@dataclasses.dataclass
class ServeConfig:
    allocator: str = "mbno"
    speed: float = 1.0                  # simulated seconds per wall second
    host: str = "127.0.0.1"             # where ground stations are
    bind_host: str = "127.0.0.1"        # where we listen
    gcs_port: int = 14550               # ground-station link: we send there (QGroundControl listens)
    gcs_local_port: int = 18570         # ... from this port (PX4 SITL's)
    api_port: int = 14540               # API/offboard link (MAVSDK, MAVROS listen there)
    api_local_port: int = 14580
    sysid: int = 1
    compid: int = 1
    tlog: str | None = None
    telemetry_every: int = 5            # ticks between telemetry snapshots (100 Hz)
    lockstep: bool = False              # the loop waits for each CiLQR plan (deterministic flight
                                        # software; ``speed`` still paces the ticks when it can)
    bridge: str = "thread"              # BRIDGE_KINDS: "thread" or "process"
    # --- security ---
    signing_key: str | None = None      # MAVLink 2 signing key file (32 bytes, mode 0600; None: no signing)
    signed_only: bool = False           # reject unsigned packets but HEARTBEAT and radio status
    # --- realism (issue 14) ---
    estimator: str = "truth"            # "truth" or "ekf" (sensors + error-state EKF)
    sensors: SensorSpec | None = None   # with "ekf" (default: the mocap preset)
    wind: WindSpec | None = None        # wind and drag on the plant (None: still air)
    seed: int = 0                       # seed of the sensors and the turbulence


class SitlServer:
    """Build with a vehicle and a config; ``start()`` then ``stop()`` (or ``serve_forever()``)."""

    def __init__(self, vehicle: VehicleParams, config: ServeConfig | None = None,
                 planner_settings: PlannerSettings | None = None) -> None:
        self.vehicle = vehicle
        self.config = cfg = config or ServeConfig()
        if cfg.allocator not in ALLOCATOR_NAMES:
            raise ValueError(f"unknown allocator {cfg.allocator!r}; choose from {', '.join(ALLOCATOR_NAMES)}")
        if not cfg.speed > 0:
            raise ValueError(f"speed must be > 0, got {cfg.speed}")
        if cfg.bridge not in BRIDGE_KINDS:
            raise ValueError(f"unknown bridge {cfg.bridge!r}; choose from {', '.join(BRIDGE_KINDS)}")
        n = vehicle.rotor_count
        self.commander = Commander(vehicle.dt, CommanderParams())
        self.planner_settings = planner_settings or PlannerSettings()
        self.stack = FlightStack(vehicle, self.commander)
        suite, wind = self._realism(vehicle, cfg)
        self.plant = Plant(vehicle, PlantState(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(n)),
                           ground=True, sensor_suite=suite, wind=wind)
        self.allocator = "mbno"
        self._pending_source: object = ...          # set by the bridge thread, installed by the loop
        if cfg.allocator == "cilqr":
            self.stack.reference_source = self._make_planner()
            self.stack.allocator.algorithm = self._make_algorithm("cilqr")
            self.allocator = "cilqr"
        self.params = self._build_params()
        self._snapshot: TelemetrySnapshot | None = None
        self.tick = 0
        self.tick_compute_max = 0.0
        self.tick_compute = np.zeros(1 << 15)        # ring of the last 32768 tick times [s] (flat memory)
        self.clock = RealTimeClock(vehicle.dt, cfg.speed)
        self._stop = threading.Event()
        self._stopped = False
        self.scheduling = None
        self._loop_thread: threading.Thread | None = None
        self.bridge = BRIDGE_KINDS[cfg.bridge](
            self.commander, self.params, lambda: self._snapshot,
            [LinkConfig("gcs", cfg.gcs_local_port, cfg.gcs_port, cfg.host, cfg.bind_host),
             LinkConfig("api", cfg.api_local_port, cfg.api_port, cfg.host, cfg.bind_host)],
            sysid=cfg.sysid, compid=cfg.compid, tlog_path=cfg.tlog, thrust_max=float(vehicle.thrust_max[0]),
            signing=self._make_signing())

    def _make_signing(self) -> Signing | None:
        """The signing state from the key file (SigningKeyError if it is unusable)."""
        cfg = self.config
        if cfg.signing_key is None:
            if cfg.signed_only:
                raise SigningKeyError("signed-only needs a signing key")
            return None
        key, stamp = load_key_file(cfg.signing_key)
        return Signing(key, cfg.signed_only, cfg.signing_key, stamp)

    def _realism(self, vehicle: VehicleParams, cfg: ServeConfig):
        """Sensors + EKF (the EKF starts at home, level, at rest) and the wind, as configured."""
        if cfg.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {cfg.estimator!r}; choose from {', '.join(ESTIMATORS)}")
        suite = None
        if cfg.estimator == "ekf":
            spec = cfg.sensors or load_sensor_spec("mocap")
            suite = SensorSuite(spec, vehicle.dt, vehicle.gravity, cfg.seed)
            self.stack.estimator = EkfEstimator(vehicle, ekf_params(spec, vehicle.dt), np.zeros(3), np.eye(3),
                                                initial_motor_thrust=self.stack.estimator.motor_thrust)
        wind = None
        if cfg.wind is not None and cfg.wind.name != "none":
            wind = WindField(cfg.wind, load_drag(vehicle), vehicle.dt, cfg.seed)
        return suite, wind

    # -- allocator switching -------------------------------------------------------------------
    def _make_planner(self) -> CiLQRPlanner:
        return CiLQRPlanner(self.vehicle, self.commander, self.planner_settings, realtime=not self.config.lockstep)

    def _make_algorithm(self, name: str) -> MBNOAllocator:
        """The allocation algorithm for an allocator: CiLQR's plan tracking keeps its thrust margin."""
        margin = self.planner_settings.model.thrust_margin if name == "cilqr" else 0.0
        return MBNOAllocator(self.vehicle, margin)

    def set_allocator(self, name: str) -> None:
        """Switch MBNO <-> CiLQR in flight. The planner and the algorithm (with its margin) are built
        here (not in the loop) and installed by the loop at a tick boundary."""
        if name == self.allocator:
            return
        self._pending_source = (self._make_planner() if name == "cilqr" else None, self._make_algorithm(name))
        self.allocator = name

    def _install_pending_source(self, tick: int = 0) -> None:
        if self._pending_source is ...:
            return
        old = self.stack.reference_source
        self.stack.reference_source, self.stack.allocator.algorithm = self._pending_source
        self._pending_source = ...
        if isinstance(old, CiLQRPlanner):
            threading.Thread(target=old.close, daemon=True).start()

    # -- parameters ----------------------------------------------------------------------------
    def _set_gains(self, **changes) -> None:
        gains = dataclasses.replace(self.stack.controller.gains, **changes)
        self.stack.controller.gains = gains
        self.vehicle = dataclasses.replace(self.vehicle, gains=gains)
        self._repack_planner()

    def _repack_planner(self) -> None:
        planner = self.stack.reference_source
        self.planner_settings.model = dataclasses.replace(self.planner_settings.model)
        if isinstance(planner, CiLQRPlanner):
            planner.params = rhno.pack_params(self.vehicle, self.planner_settings.model)

    def _set_model(self, **changes) -> None:
        self.planner_settings.model = dataclasses.replace(self.planner_settings.model, **changes)
        self._repack_planner()
        if "thrust_margin" in changes and self.allocator == "cilqr":
            # The plan-tracking QP takes the new bound at the next tick boundary, with the planner.
            self._pending_source = (self.stack.reference_source, self._make_algorithm("cilqr"))

    def _set_max_iterations(self, value: float) -> None:
        self.planner_settings.max_iterations = int(value)
        planner = self.stack.reference_source
        if isinstance(planner, CiLQRPlanner):
            planner.solver.settings.max_iterations = int(value)

    def _build_params(self) -> ParamTable:
        t = ParamTable()
        g = self.vehicle.gains
        cp = self.commander.params

        def commander_param(attr):
            return lambda v: setattr(cp, attr, float(v))

        def gain3(attr, idx):
            def apply(v):
                arr = getattr(self.stack.controller.gains, attr).copy()
                arr[list(idx)] = v
                self._set_gains(**{attr: arr})
            return apply

        t.add(Param("CA_ALLOCATOR", INT32, ALLOCATOR_NAMES.index(self.allocator), 0, 1, "",
                    "control allocation: 0 MBNO, 1 CiLQR (switchable in flight)",
                    lambda v: self.set_allocator(ALLOCATOR_NAMES[int(v)])))
        t.add(Param("CTL_POS_P", REAL32, float(g.position_p[0]), 0.0, 500.0, "N/m", "position gain K_p", gain3("position_p", (0, 1, 2))))
        t.add(Param("CTL_POS_D", REAL32, float(g.position_d[0]), 0.0, 500.0, "N s/m", "velocity gain K_d", gain3("position_d", (0, 1, 2))))
        t.add(Param("CTL_POS_I", REAL32, float(g.position_i[0]), 0.0, 100.0, "N/(m s)", "integral gain K_i", gain3("position_i", (0, 1, 2))))
        t.add(Param("CTL_ATT_P_XY", REAL32, float(g.attitude_p[0]), 0.0, 500.0, "N m/rad", "attitude gain K_R, x and y", gain3("attitude_p", (0, 1))))
        t.add(Param("CTL_ATT_P_Z", REAL32, float(g.attitude_p[2]), 0.0, 500.0, "N m/rad", "attitude gain K_R, z", gain3("attitude_p", (2,))))
        t.add(Param("CTL_ATT_D_XY", REAL32, float(g.attitude_d[0]), 0.0, 200.0, "N m s/rad", "rate gain K_w, x and y", gain3("attitude_d", (0, 1))))
        t.add(Param("CTL_ATT_D_Z", REAL32, float(g.attitude_d[2]), 0.0, 200.0, "N m s/rad", "rate gain K_w, z", gain3("attitude_d", (2,))))
        s = self.planner_settings
        t.add(Param("RHNO_MAX_ITER", INT32, s.max_iterations, 1, 50, "", "CiLQR iterations per solve", self._set_max_iterations))
        t.add(Param("RHNO_SMOOTH", REAL32, s.model.smoothing, 0.0, 10.0, "N", "motor-kink smoothing in the prediction",
                    lambda v: self._set_model(smoothing=float(v))))
        t.add(Param("RHNO_WRENCH_W", REAL32, s.model.wrench_weight, 0.0, 100.0, "1/N^2", "realized-wrench error weight",
                    lambda v: self._set_model(wrench_weight=float(v))))
        t.add(Param("RHNO_THR_MARGIN", REAL32, s.model.thrust_margin, 0.0, 10.0, "N",
                    "idle band above the lower thrust bound kept by CiLQR and its plan tracking",
                    lambda v: self._set_model(thrust_margin=float(v))))
        t.add(Param("COM_OF_LOSS_T", REAL32, cp.offboard_loss_timeout, 0.1, 60.0, "s", "offboard loss timeout", commander_param("offboard_loss_timeout")))
        t.add(Param("COM_OBL_LAND_T", REAL32, cp.offboard_hold_then_land, 0.0, 600.0, "s", "hold after offboard loss, then land", commander_param("offboard_hold_then_land")))
        t.add(Param("COM_DISARM_LAND", REAL32, cp.disarm_after_land, 0.0, 60.0, "s", "auto-disarm after landing", commander_param("disarm_after_land")))
        t.add(Param("COM_DISARM_PRFLT", REAL32, cp.disarm_preflight, 0.0, 600.0, "s", "auto-disarm when armed and not taking off", commander_param("disarm_preflight")))
        t.add(Param("MIS_TAKEOFF_ALT", REAL32, cp.takeoff_altitude, 0.5, 50.0, "m", "default takeoff altitude", commander_param("takeoff_altitude")))
        def climb(v):
            cp.climb_speed = float(v)
            self.commander.set_shaper_limits(z_vel_max_up=float(v))

        def shaper_param(attr):
            return lambda v: self.commander.set_shaper_limits(**{attr: float(v)})

        self.commander.set_shaper_limits(z_vel_max_up=cp.climb_speed)
        t.add(Param("MPC_Z_VEL_MAX_UP", REAL32, cp.climb_speed, 0.1, 5.0, "m/s", "climb speed (legs and offboard shaping)", climb))
        sh = cp.shaper
        for name, attr, hi, unit, what in (
                ("MPC_XY_VEL_MAX", "xy_vel_max", 10.0, "m/s", "offboard shaping: horizontal speed per axis"),
                ("MPC_Z_VEL_MAX_DN", "z_vel_max_dn", 5.0, "m/s", "offboard shaping: descent speed"),
                ("MPC_ACC_HOR_MAX", "acc_hor_max", 10.0, "m/s^2", "offboard shaping: horizontal acceleration"),
                ("MPC_ACC_UP_MAX", "acc_up_max", 10.0, "m/s^2", "offboard shaping: upward acceleration"),
                ("MPC_ACC_DOWN_MAX", "acc_down_max", 10.0, "m/s^2", "offboard shaping: downward acceleration"),
                ("MPC_JERK_MAX", "jerk_max", 50.0, "m/s^3", "offboard shaping: jerk"),
                ("SHP_ATT_RATE_MAX", "rate_max", 5.0, "rad/s", "offboard shaping: attitude rate per axis"),
                ("SHP_ATT_ACC_MAX", "rate_acc_max", 20.0, "rad/s^2", "offboard shaping: angular acceleration"),
                ("SHP_ATT_JERK_MAX", "rate_jerk_max", 100.0, "rad/s^3", "offboard shaping: angular jerk")):
            t.add(Param(name, REAL32, getattr(sh, attr), 0.01, hi, unit, what, shaper_param(attr)))
        t.add(Param("MPC_LAND_SPEED", REAL32, cp.land_speed, 0.1, 3.0, "m/s", "landing speed", commander_param("land_speed")))
        t.add(Param("MPC_XY_CRUISE", REAL32, cp.cruise_speed, 0.1, 5.0, "m/s", "cruise speed", commander_param("cruise_speed")))
        t.add(Param("RTL_RETURN_ALT", REAL32, cp.rtl_altitude, 0.5, 50.0, "m", "return altitude", commander_param("rtl_altitude")))
        t.add(Param("GF_MAX_HOR_DIST", REAL32, cp.max_distance, 1.0, 1000.0, "m", "flight envelope radius", commander_param("max_distance")))
        t.add(Param("GF_MAX_VER_DIST", REAL32, cp.max_altitude, 1.0, 500.0, "m", "flight envelope height", commander_param("max_altitude")))
        t.add(Param("MAV_SYS_ID", INT32, self.config.sysid, self.config.sysid, self.config.sysid, "", "system id (read only)"))
        return t

    # -- loop ----------------------------------------------------------------------------------
    def telemetry(self) -> TelemetrySnapshot | None:
        return self._snapshot

    def _publish(self, out, compute_s: float) -> None:
        s, c = self.plant.state, self.commander
        report = self.stack.estimator.report()
        # With the EKF, the pose published is the estimate the flight stack flies on.
        pose = s if report is None else out.estimate
        self._snapshot = TelemetrySnapshot(
            self.tick, self.tick * self.vehicle.dt, pose.position.copy(), pose.velocity.copy(), pose.attitude.copy(),
            pose.angular_velocity.copy(), s.motor_thrust.copy(), out.command.thrust.copy(), c.armed, c.mode.value,
            c.landed, c.mission_current, len(c.mission), self.allocator, compute_s, report)

    def _on_tick(self, tick: int, out, compute: float) -> None:
        self.tick_compute_max = max(self.tick_compute_max, compute)
        self.tick_compute[tick & (self.tick_compute.size - 1)] = compute
        if tick % self.config.telemetry_every == 0:
            self._publish(out, compute)      # stamped with this tick, as before the loop was shared
        self.tick = tick + 1

    def _loop(self) -> None:
        self.scheduling = become_loop_thread()
        loop = SimulationLoop(self.stack, self.plant, self.clock, self._on_tick, self._install_pending_source)
        loop.run(stop=self._stop)

    def start(self) -> None:
        warm_up(self.vehicle)
        if not isinstance(self.stack.reference_source, CiLQRPlanner):
            # Load (or, on a first run, compile) the planner's kernels now: switching to CiLQR in
            # flight (CA_ALLOCATOR) must not compile while the loop runs, as compiling holds the GIL.
            self._make_planner().close()
        freeze_heap()
        self.bridge.start()
        self._loop_thread = threading.Thread(target=self._loop, name="flightstack-500hz", daemon=True)
        self._loop_thread.start()

    def stop(self) -> None:
        """Stop the loop, the bridge and the planner (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        if self._loop_thread is not None:
            self._loop_thread.join(timeout=5.0)
        self.bridge.stop()
        source = self.stack.reference_source
        if isinstance(source, CiLQRPlanner):
            source.close()

    def wait(self, seconds: float | None = None) -> None:
        """Block until stopped (or for ``seconds`` of wall time)."""
        self._stop.wait(seconds)

    @property
    def tlog_path(self) -> Path | None:
        return Path(self.config.tlog) if self.config.tlog else None

"""The value of every declared parameter (flightstack.params.DECLARATIONS) for a run, read from the parts
that hold it: the one place that says which part a parameter's value lives in. ``sitl serve`` serves
these values (and binds each to its setter), ``sitl run`` and the served flight log record them, as
PX4's logger records every parameter at a log's start (Flight Review reads the configuration there).
"""

from __future__ import annotations

from typing import Callable

from flightstack.allocation import ALLOCATOR_NAMES
from flightstack.estimation.thrust_gain import ThrustGainMode
from flightstack.health.failures import DetectionMode
from flightstack.navigation.params import CommanderParams
from flightstack.params import DECLARATIONS, ParamType
from flightstack.planning.planner import PlannerSettings
from flightstack.vehicle.params import ControllerGains

from sitl.flight_log import MAV_TYPE_OCTOROTOR, LogProfile, sdlog_from_profile

#: Parameters that set a CommanderParams field / a ShaperLimits field (declared in flightstack.params).
COMMANDER_FIELDS = {
    "COM_OF_LOSS_T": "offboard_loss_timeout", "COM_OBL_LAND_T": "offboard_hold_then_land",
    "COM_DISARM_LAND": "disarm_after_land", "COM_DISARM_PRFLT": "disarm_preflight",
    "MIS_TAKEOFF_ALT": "takeoff_altitude", "MPC_LAND_SPEED": "land_speed", "MPC_XY_CRUISE": "cruise_speed",
    "RTL_RETURN_ALT": "rtl_altitude", "GF_MAX_HOR_DIST": "max_distance", "GF_MAX_VER_DIST": "max_altitude",
    "COM_DL_LOSS_T": "datalink_loss_timeout", "NAV_ACC_RAD": "acceptance_radius",
    "NAV_MC_ALT_RAD": "altitude_acceptance",
}
SHAPER_FIELDS = {
    "MPC_XY_VEL_MAX": "xy_vel_max", "MPC_Z_VEL_MAX_DN": "z_vel_max_dn", "MPC_ACC_HOR_MAX": "acc_hor_max",
    "MPC_ACC_UP_MAX": "acc_up_max", "MPC_ACC_DOWN_MAX": "acc_down_max", "MPC_JERK_MAX": "jerk_max",
    "SHP_ATT_RATE_MAX": "rate_max", "SHP_ATT_ACC_MAX": "rate_acc_max", "SHP_ATT_JERK_MAX": "rate_jerk_max",
}
#: Parameters that set a field of one of the settings dataclasses the parts hold: name -> (the group,
#: the field, the field's value from the parameter's). The groups: "failure" (flightstack.health.failures'
#: FailureSettings), "recovery" (flightstack.health.recovery's RecoverySettings), "thrust_gain"
#: (flightstack.estimation.thrust_gain's ThrustGainSettings), "gyro_filter" (flightstack.control.gyro_filter's
#: GyroFilterSettings).
SETTINGS_FIELDS: dict[str, tuple[str, str, Callable[[float], object]]] = {
    "FD_MOTOR_EN": ("failure", "mode", lambda v: DetectionMode(int(v))),
    "FD_KNOWN_DELAY": ("failure", "known_delay_ticks", int),
    "FD_MOT_THR": ("failure", "residual_threshold", float),
    "FD_MOT_TTRI": ("failure", "residual_persistence", float),
    "FD_UNALLOC_F": ("failure", "unallocated_force", float),
    "FD_UNALLOC_M": ("failure", "unallocated_torque", float),
    "FD_UNALLOC_T": ("failure", "unallocated_time", float),
    "FD_REC_EN": ("recovery", "enabled", lambda v: bool(int(v))),
    "FD_REC_MARG_F": ("recovery", "force_margin", float),
    "FD_REC_MARG_M": ("recovery", "torque_margin", float),
    "FD_REC_SETTLE": ("recovery", "settle_time", float),
    "THR_EST_EN": ("thrust_gain", "mode", lambda v: ThrustGainMode(int(v))),
    "THR_EST_HALF": ("thrust_gain", "half_life", float),
    "THR_EST_MAX": ("thrust_gain", "bound", float),
    "THR_EST_RATE": ("thrust_gain", "rate", float),
    "IMU_GYRO_CUTOFF": ("gyro_filter", "cutoff_hz", float),
}


def parameter_values(allocator: str, gains: ControllerGains, planner: PlannerSettings, commander: CommanderParams,
                     settings: dict[str, object], log_profile: LogProfile, sysid: int = 1,
                     failure_injection_enabled: bool = False) -> dict[str, float]:
    """{name: value} of every declaration, in their order. settings: the groups of SETTINGS_FIELDS by
    name. RuntimeError if a declaration has no value here or a value names no declaration (a parameter
    added to one side only)."""
    values: dict[str, float] = {
        "CA_ALLOCATOR": ALLOCATOR_NAMES.index(allocator),
        "CTL_POS_P": gains.position_p[0], "CTL_POS_D": gains.position_d[0], "CTL_POS_I": gains.position_i[0],
        "CTL_ATT_P_XY": gains.attitude_p[0], "CTL_ATT_P_Z": gains.attitude_p[2],
        "CTL_ATT_D_XY": gains.attitude_d[0], "CTL_ATT_D_Z": gains.attitude_d[2],
        "RHNO_MAX_ITER": planner.max_iterations, "RHNO_SMOOTH": planner.model.smoothing,
        "RHNO_WRENCH_W": planner.model.wrench_weight, "RHNO_THR_MARGIN": planner.model.thrust_margin,
        "MPC_Z_VEL_MAX_UP": commander.climb_speed, "NAV_DLL_ACT": commander.datalink_loss_action,
        "MAV_SYS_ID": sysid, "MAV_TYPE": MAV_TYPE_OCTOROTOR, "SDLOG_PROFILE": sdlog_from_profile(log_profile),
        "LNDMC_GND_HGT": commander.land_detector.max_ground_height,
        "LNDMC_GND_SPD": commander.land_detector.max_ground_speed,
        "LNDMC_TKO_HGT": commander.land_detector.takeoff_height,
        "SYS_FAILURE_EN": int(failure_injection_enabled),
    }
    values.update({name: getattr(commander, attr) for name, attr in COMMANDER_FIELDS.items()})
    values.update({name: getattr(commander.shaper, attr) for name, attr in SHAPER_FIELDS.items()})
    values.update({name: float(getattr(settings[group], attr)) for name, (group, attr, _) in SETTINGS_FIELDS.items()})
    unbound = [d.name for d in DECLARATIONS if d.name not in values]
    undeclared = sorted(values.keys() - {d.name for d in DECLARATIONS})
    if unbound or undeclared:
        raise RuntimeError(f"parameters declared but without a value: {unbound}; valued but not declared: {undeclared}")
    return {d.name: float(values[d.name]) for d in DECLARATIONS}


def log_values(values: dict[str, float]) -> list[tuple[str, int | float]]:
    """As a ULog's parameter records: INT32 parameters as int, the others as float."""
    types = {d.name: d.type for d in DECLARATIONS}
    return [(name, int(value) if types[name] == ParamType.INT32 else float(value)) for name, value in values.items()]

"""Parameters of the navigation modules, with PX4's names where PX4 has one.

One object shared by the commander and the navigator: the parameter protocol sets its fields in
place (``setattr``), and both see the change from the next tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from flightstack.params import default
from flightstack.setpoint.shaper import ShaperLimits
from flightstack.navigation.land_detector import LandDetectorParams


#: m/s, the highest mission speed (DO_CHANGE_SPEED is limited to it; MPC_XY_CRUISE's upper bound).
MAX_CRUISE_SPEED = 5.0


@dataclass
class CommanderParams:
    """Parameters of the commander, with PX4's names where PX4 has one; the defaults are the
    declarations' (flightstack.params.commander)."""

    takeoff_altitude: float = default("MIS_TAKEOFF_ALT")          # m      MIS_TAKEOFF_ALT
    climb_speed: float = default("MPC_Z_VEL_MAX_UP")               # m/s    MPC_Z_VEL_MAX_UP (peak of the profile)
    land_speed: float = default("MPC_LAND_SPEED")                # m/s    MPC_LAND_SPEED
    cruise_speed: float = default("MPC_XY_CRUISE")              # m/s    MPC_XY_CRUISE
    turn_rate: float = 0.5                 # rad/s  peak angular rate of maneuvers
    rtl_altitude: float = default("RTL_RETURN_ALT")              # m      RTL_RETURN_ALT
    offboard_loss_timeout: float = default("COM_OF_LOSS_T")     # s      COM_OF_LOSS_T
    offboard_hold_then_land: float = default("COM_OBL_LAND_T")   # s      hold this long after offboard loss, then land
    datalink_loss_timeout: float = default("COM_DL_LOSS_T")    # s      COM_DL_LOSS_T: no GCS heartbeat this long = link lost
    datalink_loss_action: int = int(default("NAV_DLL_ACT"))          # -      NAV_DLL_ACT (DataLinkLossAction): 0 disabled
    disarm_after_land: float = default("COM_DISARM_LAND")         # s      COM_DISARM_LAND
    disarm_preflight: float = default("COM_DISARM_PRFLT")         # s      COM_DISARM_PRFLT: armed on the ground, never took off
    max_distance: float = default("GF_MAX_HOR_DIST")            # m      GF_MAX_HOR_DIST: setpoints beyond are rejected
    max_altitude: float = default("GF_MAX_VER_DIST")             # m      GF_MAX_VER_DIST
    acceptance_radius: float = default("NAV_ACC_RAD")          # m      NAV_ACC_RAD (PX4's multicopter default): waypoint reached
    altitude_acceptance: float = default("NAV_MC_ALT_RAD")     # m      NAV_MC_ALT_RAD: vertical acceptance of a waypoint
    shaper: ShaperLimits = field(default_factory=ShaperLimits)   # offboard setpoint shaping (MPC_JERK_MAX, ...)
    land_detector: LandDetectorParams = field(default_factory=LandDetectorParams)   # contact thresholds


__all__ = ["CommanderParams", "MAX_CRUISE_SPEED"]


#: The parameters that are CommanderParams fields / ShaperLimits fields (declared in flightstack/params/;
#: bound by ``Commander.param_bindings``).
COMMANDER_PARAM_FIELDS = {
    "COM_OF_LOSS_T": "offboard_loss_timeout", "COM_OBL_LAND_T": "offboard_hold_then_land",
    "COM_DISARM_LAND": "disarm_after_land", "COM_DISARM_PRFLT": "disarm_preflight",
    "MIS_TAKEOFF_ALT": "takeoff_altitude", "MPC_LAND_SPEED": "land_speed", "MPC_XY_CRUISE": "cruise_speed",
    "RTL_RETURN_ALT": "rtl_altitude", "GF_MAX_HOR_DIST": "max_distance", "GF_MAX_VER_DIST": "max_altitude",
    "COM_DL_LOSS_T": "datalink_loss_timeout", "NAV_ACC_RAD": "acceptance_radius",
    "NAV_MC_ALT_RAD": "altitude_acceptance",
}
SHAPER_PARAM_FIELDS = {
    "MPC_XY_VEL_MAX": "xy_vel_max", "MPC_Z_VEL_MAX_DN": "z_vel_max_dn", "MPC_ACC_HOR_MAX": "acc_hor_max",
    "MPC_ACC_UP_MAX": "acc_up_max", "MPC_ACC_DOWN_MAX": "acc_down_max", "MPC_JERK_MAX": "jerk_max",
    "SHP_ATT_RATE_MAX": "rate_max", "SHP_ATT_ACC_MAX": "rate_acc_max", "SHP_ATT_JERK_MAX": "rate_jerk_max",
}

"""Parameters of the offboard setpoint shaper (PX4's MPC_* names where PX4 has one)."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("MPC_XY_VEL_MAX", ParamType.REAL32, 1.0, 0.01, 10.0, "m/s", "offboard shaping: horizontal speed per axis"),
    ParamDecl("MPC_Z_VEL_MAX_DN", ParamType.REAL32, 0.5, 0.01, 5.0, "m/s", "offboard shaping: descent speed"),
    ParamDecl("MPC_ACC_HOR_MAX", ParamType.REAL32, 1.5, 0.01, 10.0, "m/s^2", "offboard shaping: horizontal acceleration"),
    ParamDecl("MPC_ACC_UP_MAX", ParamType.REAL32, 1.5, 0.01, 10.0, "m/s^2", "offboard shaping: upward acceleration"),
    ParamDecl("MPC_ACC_DOWN_MAX", ParamType.REAL32, 1.5, 0.01, 10.0, "m/s^2", "offboard shaping: downward acceleration"),
    ParamDecl("MPC_JERK_MAX", ParamType.REAL32, 4.0, 0.01, 50.0, "m/s^3", "offboard shaping: jerk"),
    ParamDecl("SHP_ATT_RATE_MAX", ParamType.REAL32, 1.0, 0.01, 5.0, "rad/s", "offboard shaping: attitude rate per axis"),
    ParamDecl("SHP_ATT_ACC_MAX", ParamType.REAL32, 2.0, 0.01, 20.0, "rad/s^2", "offboard shaping: angular acceleration"),
    ParamDecl("SHP_ATT_JERK_MAX", ParamType.REAL32, 8.0, 0.01, 100.0, "rad/s^3", "offboard shaping: angular jerk"),
)

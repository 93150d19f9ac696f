"""Parameters of the commander and the navigator: failsafes, auto-disarm, legs, the flight envelope."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("COM_OF_LOSS_T", ParamType.REAL32, 1.0, 0.1, 60.0, "s", "offboard loss timeout"),
    ParamDecl("COM_OBL_LAND_T", ParamType.REAL32, 5.0, 0.0, 600.0, "s", "hold after offboard loss, then land"),
    ParamDecl("COM_DISARM_LAND", ParamType.REAL32, 2.0, 0.0, 60.0, "s", "auto-disarm after landing"),
    ParamDecl("COM_DISARM_PRFLT", ParamType.REAL32, 10.0, 0.0, 600.0, "s", "auto-disarm when armed and not taking off"),
    ParamDecl("MIS_TAKEOFF_ALT", ParamType.REAL32, 2.5, 0.5, 50.0, "m", "takeoff altitude, also the lowest (PX4)"),
    ParamDecl("MPC_Z_VEL_MAX_UP", ParamType.REAL32, 1.0, 0.1, 5.0, "m/s", "climb speed (legs and offboard shaping)"),
    ParamDecl("MPC_LAND_SPEED", ParamType.REAL32, 0.7, 0.1, 3.0, "m/s", "landing speed"),
    ParamDecl("MPC_XY_CRUISE", ParamType.REAL32, 1.0, 0.1, 5.0, "m/s", "cruise speed"),
    ParamDecl("RTL_RETURN_ALT", ParamType.REAL32, 3.0, 0.5, 50.0, "m", "return altitude"),
    ParamDecl("GF_MAX_HOR_DIST", ParamType.REAL32, 100.0, 1.0, 1000.0, "m", "flight envelope radius"),
    ParamDecl("GF_MAX_VER_DIST", ParamType.REAL32, 50.0, 1.0, 500.0, "m", "flight envelope height"),
    ParamDecl("NAV_ACC_RAD", ParamType.REAL32, 2.0, 0.05, 200.0, "m",
              "waypoint acceptance radius (when the item's param2 is 0)"),
    ParamDecl("NAV_MC_ALT_RAD", ParamType.REAL32, 0.8, 0.05, 200.0, "m", "vertical acceptance of a waypoint"),
    # GCS link loss, PX4's names, values and range (commander's COM_DL_LOSS_T, navigator's NAV_DLL_ACT).
    ParamDecl("COM_DL_LOSS_T", ParamType.REAL32, 10.0, 5.0, 300.0, "s",
              "GCS link loss: no GCS heartbeat this long while armed triggers NAV_DLL_ACT"),
    ParamDecl("NAV_DLL_ACT", ParamType.INT32, 0, 0, 6, "",
              "GCS link loss action: 0 disabled, 1 hold, 2 return, 3 land, 5 disarm, 6 terminate"),
)

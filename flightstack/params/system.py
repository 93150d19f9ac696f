"""System parameters."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("MAV_SYS_ID", ParamType.INT32, None, 1, 255, "", "system id (read only)",
              "the server's --sysid (the range is that one value)"),
    ParamDecl("MAV_TYPE", ParamType.INT32, None, 14, 14, "",
              "vehicle type (read only), as log viewers read it from a flight log", "MAV_TYPE_OCTOROTOR (14)"),
    ParamDecl("SDLOG_PROFILE", ParamType.INT32, None, 0, 4095, "",
              "flight log topics: bit 0 default set, bit 4 high rate (500 Hz allocator); next arming",
              "the server's --log-profile (1 default, 17 high-rate)"),
)

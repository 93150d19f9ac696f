"""System parameters."""

from . import ParamDecl, ParamType

PARAMS = (
    ParamDecl("MAV_SYS_ID", ParamType.INT32, None, 1, 255, "", "system id (read only)",
              "the server's --sysid (the range is that one value)"),
)

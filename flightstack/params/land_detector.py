"""Parameters of the land detector (thresholds above home; this project's names: PX4's LNDMC_*
split the speed by axis)."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("LNDMC_GND_HGT", ParamType.REAL32, 0.03, 0.005, 0.5, "m",
              "land detector: at or below this height above home the vehicle may be on the ground"),
    ParamDecl("LNDMC_GND_SPD", ParamType.REAL32, 0.2, 0.01, 2.0, "m/s",
              "land detector: and slower than this (norm of the velocity)"),
    ParamDecl("LNDMC_TKO_HGT", ParamType.REAL32, 0.1, 0.01, 1.0, "m",
              "land detector: above this height it has taken off (above LNDMC_GND_HGT: hysteresis)"),
)

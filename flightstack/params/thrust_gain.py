"""Parameters of the in-flight motor-effectiveness (thrust gain) estimator and of allocating with
its estimate (docs/thrust_estimation.md)."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("THR_EST_EN", ParamType.INT32, 1, 0, 2, "",
              "motor thrust gains: 0 off, 1 learned in flight and allocated with, 2 learned and logged only"),
    ParamDecl("THR_EST_HALF", ParamType.REAL32, 20.0, 0.5, 3600.0, "s",
              "thrust-gain estimator: half-life of the forgetting (older data weighs half)"),
    ParamDecl("THR_EST_MAX", ParamType.REAL32, 0.3, 0.01, 0.5, "",
              "thrust-gain estimator: bound on each motor's relative gain |delta_hat|"),
    ParamDecl("THR_EST_RATE", ParamType.REAL32, 0.1, 0.0001, 1.0, "1/s",
              "allocation: largest change per second of the gains it allocates with"),
)

"""Parameters of the CiLQR planner (RHNO) and its prediction model."""

from flightstack.params import ParamDecl, ParamType

PARAMS = (
    ParamDecl("RHNO_MAX_ITER", ParamType.INT32, 3, 1, 50, "", "CiLQR iterations per solve"),
    ParamDecl("RHNO_SMOOTH", ParamType.REAL32, 0.5, 0.0, 10.0, "N", "motor-kink smoothing in the prediction"),
    ParamDecl("RHNO_WRENCH_W", ParamType.REAL32, 0.0, 0.0, 100.0, "1/N^2", "realized-wrench error weight"),
    ParamDecl("RHNO_LEAK_W", ParamType.REAL32, 0.0, 0.0, 1000.0, "1/N^2",
              "weight of the expected wrench leaked along the nullspace by motor gains still unknown (0: off)"),
    ParamDecl("RHNO_THR_MARGIN", ParamType.REAL32, 0.5, 0.0, 10.0, "N",
              "idle band above the lower thrust bound kept by CiLQR and its plan tracking"),
)

"""The vehicle's equations, each written once and shared by the loop, the plant and the planner:
``equations`` (SO(3), the control laws, the motor model, the rigid body, the allocation's wrench),
``jacobians`` (their derivatives, checked against finite differences in the tests) and ``smallmat``
(the fixed-size matrix products the compiled kernels use), ``frames`` (PX4's frames: world NED and
body FRD against ours, ENU and FLU, with the quaternion and geodetic conversions the MAVLink bridge
and the flight log share).
"""

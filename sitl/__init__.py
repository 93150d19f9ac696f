"""SITL: the plant (rigid body, asymmetric motors, sensors) and the harness that runs it with the
flight stack, in lockstep or in real time."""

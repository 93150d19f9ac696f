"""The loop's setpoint stage: ``sources`` (the setpoint-source protocol, the reference previews the
planner reads, the scripted-trajectory source), ``trajectory`` (minimum-jerk pose segments, the
paper's manoeuvre) and ``shaper`` (PX4's jerk-limited setpoint smoothing, compiled, with its preview).
"""

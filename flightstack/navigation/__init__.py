"""Navigation: PX4's commander, navigator and land detector as three small classes without I/O.

:mod:`.status` holds what they share (the mode, arming, the clock and the outbox: PX4's
vehicle_status topic), :mod:`.land_detector` says whether the vehicle is on the ground,
:mod:`.navigator` turns missions, maneuvers and offboard setpoints into the reference, and
:mod:`.commander` arms, switches modes and runs the failsafes; its :class:`~.commander.Commander`
is the thread-safe facade the loop and the MAVLink bridge use.
"""

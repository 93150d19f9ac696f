"""Navigation: PX4's commander, navigator and land detector as three small classes without I/O.

:mod:`.status` holds what they share (the mode, arming, the clock and the outbox: PX4's
vehicle_status topic), :mod:`.land_detector` says whether the vehicle is on the ground,
:mod:`.navigator` turns maneuvers and offboard setpoints into the reference (:mod:`.mission`
flies missions through its legs), and
:mod:`.commander` arms, switches modes and runs the failsafes; its :class:`~.commander.Commander`
is the thread-safe facade the loop and the MAVLink bridge use. The names below are what the bridge,
the server, the tools and the tests import.
"""

from flightstack.navigation.commander import FAILURE_INJECTION_DISABLED, Commander
from flightstack.navigation.land_detector import LandDetector, LandDetectorParams
from flightstack.navigation.mission import Mission, MissionItem, MissionKind
from flightstack.navigation.navigator import Navigator
from flightstack.navigation.poses import level_attitude, rotation_between
from flightstack.navigation.params import CommanderParams
from flightstack.navigation.status import CommandResult, MissionState, NavMode, VehicleStatus

__all__ = ["FAILURE_INJECTION_DISABLED", "Commander", "CommanderParams", "CommandResult", "LandDetector",
           "LandDetectorParams", "Mission", "MissionItem", "MissionKind", "MissionState", "NavMode", "Navigator", "VehicleStatus",
           "level_attitude", "rotation_between"]

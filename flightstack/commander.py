"""Commander, navigator and land detector of a served vehicle: the facade module.

The code lives in :mod:`flightstack.navigation` (split as PX4 splits it: commander, navigator,
land detector); this module keeps the names the bridge, the server, the tools and the tests import.
"""

from __future__ import annotations

from flightstack.navigation.commander import FAILURE_INJECTION_DISABLED, Commander
from flightstack.navigation.land_detector import LandDetector, LandDetectorParams
from flightstack.navigation.navigator import MissionItem, MissionKind, Navigator, level_attitude, rotation_between
from flightstack.navigation.params import CommanderParams
from flightstack.navigation.status import CommandResult, MissionState, NavMode, VehicleStatus

__all__ = ["FAILURE_INJECTION_DISABLED", "MissionKind", "MissionState", "level_attitude", "NavMode", "CommanderParams", "CommandResult", "MissionItem", "Commander", "rotation_between",
           "Navigator", "LandDetector", "LandDetectorParams", "VehicleStatus"]

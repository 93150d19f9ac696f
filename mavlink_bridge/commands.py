"""COMMAND_LONG / COMMAND_INT (and SET_MODE): a table of handlers keyed by MAV_CMD, each answered by a
COMMAND_ACK, with a STATUSTEXT giving the reason of a refusal, as PX4's commander answers.

The vehicle's commands (arm, takeoff, modes, ...) are here; other parts add theirs to the table
(the streams answer SET_MESSAGE_INTERVAL and REQUEST_MESSAGE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import FAILURE_INJECTION_DISABLED, MissionState, NavMode, rotation_between

from flightstack.model import frames
from mavlink_bridge.modes import FLIGHT_TO_NAV, FlightMode, encode_custom_mode

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices
    from mavlink_bridge.receiver import MessageHandler

#: MAV_CMD_COMPONENT_ARM_DISARM's param2 that forces a disarm in flight (PX4's and ArduPilot's value).
FORCE_MAGIC = 21196
#: MAV_CMD_DO_PAUSE_CONTINUE's param1.
PAUSE, CONTINUE = 0.0, 1.0
#: MAV_CMD_INJECT_FAILURE's motor failure types -> restore (True: the motor works again).
MOTOR_FAILURE_TYPES = {ML.FAILURE_TYPE_OFF: False, ML.FAILURE_TYPE_OK: True}


@dataclass(frozen=True)
class Ack:
    """A command's answer: the COMMAND_ACK result, why (sent as STATUSTEXT), and a message that
    follows the ACK (the one REQUEST_MESSAGE asked for)."""

    result: int
    reason: str = ""
    reply: object | None = None
    warning: bool = False          # an accepted command's reason is a warning (else it is info)

    @classmethod
    def of(cls, outcome) -> Ack:
        """The ACK of a commander outcome (``accepted``, ``reason``, ``warning``): refusals are
        DENIED; an acceptance says its reason too (PX4's "Using minimum takeoff altitude")."""
        if outcome.accepted:
            return cls(ML.MAV_RESULT_ACCEPTED, outcome.reason, warning=outcome.warning)
        return cls(ML.MAV_RESULT_DENIED, outcome.reason)


#: (link, param1..param7, is COMMAND_INT) -> the answer. COMMAND_INT's x, y are lat, lon * 1e7.
CommandHandler = Callable[[object, list, bool], Ack]


def _all_finite(values) -> bool:
    return all(math.isfinite(x) for x in values)


class Commands:
    """The command table of a bridge and the ACKs."""

    def __init__(self, module: BridgeServices) -> None:
        self.module = module
        self.handlers: dict[int, CommandHandler] = {
            ML.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            ML.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            ML.MAV_CMD_NAV_LAND: lambda link, p, is_int: Ack.of(module.commander.land()),
            ML.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda link, p, is_int: Ack.of(module.commander.rtl()),
            ML.MAV_CMD_MISSION_START: self._mission_start,
            ML.MAV_CMD_DO_SET_MODE: self._do_set_mode,
            ML.MAV_CMD_DO_REPOSITION: self._reposition,
            ML.MAV_CMD_DO_PAUSE_CONTINUE: self._pause_continue,
            ML.MAV_CMD_INJECT_FAILURE: self._inject_failure,
        }

    def add(self, handlers: dict[int, CommandHandler]) -> None:
        """Add another part's commands to the table."""
        self.handlers.update(handlers)

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_COMMAND_LONG: self.on_command_long,
            ML.MAVLINK_MSG_ID_COMMAND_INT: self.on_command_int,
            ML.MAVLINK_MSG_ID_SET_MODE: self.on_set_mode,
        }

    # -- dispatch and answers ------------------------------------------------------------------
    def on_command_long(self, link, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self.execute(link, msg.command, params, is_int=False)

    def on_command_int(self, link, msg) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self.execute(link, msg.command, params, is_int=True)

    def on_set_mode(self, link, msg) -> None:
        # The deprecated SET_MODE message is answered as the command that replaces it.
        self.answer(link, ML.MAV_CMD_DO_SET_MODE, self._set_custom_mode(int(msg.custom_mode)))

    def execute(self, link, command: int, params: list, is_int: bool) -> None:
        handler = self.handlers.get(command)
        ack = handler(link, params, is_int) if handler is not None else Ack(ML.MAV_RESULT_UNSUPPORTED)
        self.answer(link, command, ack)

    def answer(self, link, command: int, ack: Ack) -> None:
        """The COMMAND_ACK, then the reason, then the reply (the order a ground station expects)."""
        self.module.answer(link, ML.MAVLink_command_ack_message(command, ack.result, 0, 0, *link.peer))
        if ack.reason:
            info = ack.result == ML.MAV_RESULT_ACCEPTED and not ack.warning
            self.module.statustext(ack.reason, ML.MAV_SEVERITY_INFO if info else ML.MAV_SEVERITY_WARNING, link)
        if ack.result != ML.MAV_RESULT_ACCEPTED:
            self.module.counters["commands_refused"] += 1
        if ack.reply is not None:
            self.module.answer(link, ack.reply)

    # -- the vehicle's commands ----------------------------------------------------------------
    def _arm_disarm(self, link, p: list, is_int: bool) -> Ack:
        if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
            return Ack(ML.MAV_RESULT_DENIED, "arm: param1 must be 0 or 1")
        if p[0] == 1.0:
            snap = self.module.telemetry()
            estimate_ok = snap is not None and bool(np.all(np.isfinite(snap.position)))
            return Ack.of(self.module.commander.arm(estimate_ok))
        return Ack.of(self.module.commander.disarm(force=(p[1] == FORCE_MAGIC)))

    def _takeoff(self, link, p: list, is_int: bool) -> Ack:
        alt = p[6] - frames.HOME_ALT_M if math.isfinite(p[6]) else None       # NaN: the default height
        return Ack.of(self.module.commander.takeoff(alt))

    def _mission_start(self, link, p: list, is_int: bool) -> Ack:
        """param1: the first item. A paused mission continues from its current item when param1 is
        0 (what ground stations send to start), -1 or NaN; another item is jumped to."""
        commander = self.module.commander
        first = int(p[0]) if math.isfinite(p[0]) and p[0] >= 0 else None
        if first == 0 and commander.mission_state == MissionState.PAUSED:
            first = None
        return Ack.of(commander.mission_start(first))

    def _pause_continue(self, link, p: list, is_int: bool) -> Ack:
        """MAV_CMD_DO_PAUSE_CONTINUE: param1 0 holds where the vehicle is (AUTO.LOITER, as PX4),
        1 continues the mission from its current item."""
        if p[0] == PAUSE:
            if self.module.commander.mode != NavMode.MISSION:
                return Ack(ML.MAV_RESULT_DENIED, "pause: no mission being flown")
            return Ack.of(self.module.commander.set_mode(NavMode.LOITER))
        if p[0] == CONTINUE:
            return Ack.of(self.module.commander.mission_start(None))
        return Ack(ML.MAV_RESULT_DENIED, "pause/continue: param1 must be 0 or 1")

    def _do_set_mode(self, link, p: list, is_int: bool) -> Ack:
        if not _all_finite(p[:3]):
            return Ack(ML.MAV_RESULT_DENIED, "set mode: non-finite parameters")
        return self._set_custom_mode(encode_custom_mode(int(p[1]), int(p[2])))

    def _set_custom_mode(self, custom_mode: int) -> Ack:
        try:
            mode = FlightMode.from_custom_mode(custom_mode)
        except ValueError as exc:
            return Ack(ML.MAV_RESULT_DENIED, str(exc))
        return Ack.of(self.module.commander.set_mode(FLIGHT_TO_NAV[mode]))

    def _reposition(self, link, p: list, is_int: bool) -> Ack:
        lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if is_int else (p[4], p[5])
        if not _all_finite((lat, lon, p[6])):
            return Ack(ML.MAV_RESULT_DENIED, "reposition: position must be finite")
        target = frames.global_to_local(lat, lon, p[6] - frames.HOME_ALT_M)
        rotation = None
        snap = self.module.telemetry()
        if math.isfinite(p[3]) and snap is not None:              # param4 yaw [deg]; NaN: keep it
            target_R = frames.level_attitude_from_ned_yaw(math.radians(p[3]))
            rotation = rotation_between(snap.attitude, target_R)
        return Ack.of(self.module.commander.reposition(target, rotation))

    # -- failure injection (PX4: SYS_FAILURE_EN gates it; FailureInjector handles motors) ----------
    def _inject_failure(self, link, p: list, is_int: bool) -> Ack:
        """MAV_CMD_INJECT_FAILURE: param1 unit, param2 type, param3 instance (1-based, 0 all).
        Motors only, OFF or OK (what PX4's FailureInjector supports for them)."""
        commander = self.module.commander
        if not commander.failure_injection_enabled:
            return Ack(ML.MAV_RESULT_DENIED, FAILURE_INJECTION_DISABLED)
        if not _all_finite(p[:3]):
            return Ack(ML.MAV_RESULT_DENIED, "failure injection: non-finite parameters")
        unit, failure_type, instance = (int(round(x)) for x in p[:3])
        if unit != ML.FAILURE_UNIT_SYSTEM_MOTOR:
            return Ack(ML.MAV_RESULT_UNSUPPORTED, f"failure injection: unit {unit} not supported (motors only)")
        restore = MOTOR_FAILURE_TYPES.get(failure_type)
        if restore is None:
            return Ack(ML.MAV_RESULT_UNSUPPORTED, f"failure injection: type {failure_type} not supported (off, ok)")
        return Ack.of(commander.inject_motor_failure(instance, restore))


"""A MAVProxy module for the tests (MAVProxy's module API): once the vehicle's first heartbeat has
arrived, it runs the commands of ``$MAVPROXY_DRIVER_COMMANDS`` (';'-separated) one a second, as a
user typing them would; ``sleep N`` waits N seconds. Load it with ``--cmd "module load mavproxy_driver"``
(this folder on PYTHONPATH). MAVProxy's --cmd runs before the link is up, so commands cannot go there."""

import os
import time

from MAVProxy.modules.lib import mp_module

COMMAND_GAP_S = 1.0


class DriverModule(mp_module.MPModule):
    def __init__(self, mpstate):
        super().__init__(mpstate, "mavproxy_driver", "runs test commands after connect")
        self.commands = [c.strip() for c in os.environ.get("MAVPROXY_DRIVER_COMMANDS", "").split(";") if c.strip()]
        self.next_at = None

    def mavlink_packet(self, m):
        if self.next_at is None and m.get_type() == "HEARTBEAT":
            self.next_at = time.time() + COMMAND_GAP_S

    def idle_task(self):
        if self.next_at is None or not self.commands or time.time() < self.next_at:
            return
        command = self.commands.pop(0)
        print(f"driver: {command}", flush=True)
        if command.startswith("sleep "):
            self.next_at = time.time() + float(command.split()[1])
            return
        self.mpstate.functions.process_stdin(command)
        self.next_at = time.time() + COMMAND_GAP_S


def init(mpstate):
    return DriverModule(mpstate)

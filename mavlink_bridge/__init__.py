"""MAVLink over UDP for the served vehicle (pymavlink encoding, PX4 conventions).

``bridge.MavlinkBridge`` runs the links and wires the protocols, split as PX4's mavlink module is:
``receiver`` (reading, parsing, dispatch), ``streams`` (telemetry), ``commands``, ``mission_protocol``,
``param_protocol``, ``offboard`` (setpoints) and ``timesync``. ``frames`` converts ENU/FLU to NED/FRD;
``modes`` encodes PX4's custom_mode; ``signing`` is MAVLink 2 message signing; ``mission`` and ``params`` hold the protocol data; ``tlog``
writes the log; ``client`` has small pymavlink ground-station helpers for tools and tests.
"""

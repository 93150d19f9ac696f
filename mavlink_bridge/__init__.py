"""MAVLink over UDP for the served vehicle (pymavlink encoding, PX4 conventions).

``bridge.MavlinkBridge`` runs the links; ``frames`` converts ENU/FLU to NED/FRD; ``modes`` encodes
PX4's custom_mode; ``mission`` and ``params`` hold the protocol data; ``tlog`` writes the log;
``client`` has small pymavlink ground-station helpers for tools and tests.
"""

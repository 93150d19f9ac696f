"""MAVLink bridge (UDP, pymavlink). Not implemented yet: see issue 4. Nothing here pretends to work."""

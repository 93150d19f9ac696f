"""The vehicle as data: ``params`` (the parameters and their validating loader, which names the bad
field), ``battery`` (the pack and its discharge model) and ``data/*.toml`` (the shipped vehicles,
a unit and a source on every value).
"""

from flightstack.vehicle.params import VehicleConfigError, VehicleParams, load_vehicle, parse_vehicle

__all__ = ["VehicleConfigError", "VehicleParams", "load_vehicle", "parse_vehicle"]

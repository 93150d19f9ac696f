"""The battery model and its vehicle data: physics checks by hand (charge = integral of current,
terminal voltage = V_oc - I R, delivered power = P), bad fields named, and SYS_STATUS's load
computed from the vehicle's own period."""

from __future__ import annotations

import copy
import math
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

from flightstack.vehicle.battery import BatteryModel
from flightstack.vehicle.params import DEFAULT_VEHICLE, VehicleConfigError, load_vehicle, parse_vehicle


@pytest.fixture(scope="module")
def raw():
    with open(DEFAULT_VEHICLE, "rb") as fh:
        return tomllib.load(fh)


def test_the_vehicle_file_gives_the_battery_with_its_units():
    b = load_vehicle().battery
    assert (b.cells, b.capacity_mah, b.internal_resistance) == (6, 5000.0, 0.018)
    assert (b.cell_voltage_full, b.cell_voltage_empty) == (4.2, 3.5)


def test_constant_draw_consumes_current_times_time_and_drops_i_r():
    params = load_vehicle().battery
    model = BatteryModel(params)
    thrust = np.full(8, 6.0)
    first = model.update(thrust, 0.0)
    for _ in range(600):                                  # 60 s in 0.1 s steps
        state = model.update(thrust, 0.1)
    # The current barely changes as the pack drains: the charge is within 1 % of I t.
    assert state.consumed_mah == pytest.approx(first.current * 60.0 / 3.6, rel=0.01)
    assert state.voltage == pytest.approx(state.open_circuit_voltage - state.current * params.internal_resistance)
    # The current delivers the electrical power of the rotors (momentum theory) at the terminals.
    area = math.pi * params.rotor_diameter ** 2 / 4
    power = 8 * 6.0 ** 1.5 / math.sqrt(2 * params.air_density * area) / params.propulsion_efficiency
    assert (state.current - params.avionics_current) * state.voltage == pytest.approx(power, rel=1e-9)
    # Open-circuit voltage is linear in the charge left between the empty and full cell voltages.
    remaining = 1 - state.consumed_mah / params.capacity_mah
    assert state.open_circuit_voltage == pytest.approx(
        6 * (3.5 + 0.7 * remaining)) and state.remaining == pytest.approx(remaining)


def test_idle_motors_draw_only_the_avionics():
    model = BatteryModel(load_vehicle().battery)
    assert model.update(np.zeros(8), 1.0).current == pytest.approx(0.5)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["battery"].update(cells=2.5), "battery.cells"),
    (lambda d: d["battery"].update(capacity=-1.0), "battery.capacity"),
    (lambda d: d["battery"].update(internal_resistance="low"), "battery.internal_resistance"),
    (lambda d: d["battery"].update(cell_voltage_empty=4.3), "battery.cell_voltage_empty"),
    (lambda d: d["battery"].pop("rotor_diameter"), "battery.rotor_diameter"),
    (lambda d: d["battery"].update(propulsion_efficiency=1.5), "battery.propulsion_efficiency"),
    (lambda d: d["battery"].update(avionics_current=-0.1), "battery.avionics_current"),
])
def test_bad_battery_field_is_named(raw, mutate, field):
    data = copy.deepcopy(raw)
    mutate(data)
    with pytest.raises(VehicleConfigError, match=field):
        parse_vehicle(data)


def test_a_vehicle_without_a_battery_table_has_none(raw):
    data = copy.deepcopy(raw)
    data.pop("battery")
    assert parse_vehicle(data).battery is None


@pytest.mark.parametrize("rate_hz, compute_s, load", [(500.0, 0.001, 500), (250.0, 0.001, 250), (1000.0, 0.0005, 500)])
def test_sys_status_load_is_the_tick_time_over_the_vehicle_period(rate_hz, compute_s, load):
    from mavlink_bridge.streams import Streams
    commander = SimpleNamespace(dt=1.0 / rate_hz, within_envelope=lambda p: True)
    module = SimpleNamespace(commander=commander, counters={"rx_malformed": 0})
    snap = SimpleNamespace(tick_compute_s=compute_s, armed=False, estimator=None, position=np.zeros(3), failed_motors=0)
    assert Streams(module, 1.0)._sys_status(snap).load == load

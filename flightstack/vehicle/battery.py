"""A simple battery: open-circuit voltage linear in the charge left, one internal resistance, and the
current the motors draw for their thrust (ideal momentum-theory power over a propulsion efficiency).

Cheap and pure: :meth:`BatteryModel.update` takes the motor thrusts and the time since the last call.
The MAVLink bridge runs it once per telemetry snapshot in its own thread, never in the 500 Hz loop.
The vehicle file's ``[battery]`` table holds the data (``flightstack/vehicle/data/*.toml``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: mAh per ampere-second.
MAH_PER_AMPERE_SECOND = 1000.0 / 3600.0


@dataclass(frozen=True)
class BatteryParams:
    """A battery pack and the propulsion that drains it (vehicle data, SI units but capacity)."""

    cells: int                        # -, in series
    capacity_mah: float               # mAh
    internal_resistance: float        # ohm, the whole pack
    cell_voltage_full: float          # V, open circuit at full charge
    cell_voltage_empty: float         # V, open circuit at the usable end of the charge
    rotor_diameter: float             # m
    propulsion_efficiency: float      # -, ideal induced power / electrical power (figure of merit x motor x ESC)
    air_density: float                # kg/m^3
    avionics_current: float           # A, drawn whatever the motors do


@dataclass(frozen=True, slots=True)
class BatteryState:
    voltage: float                    # V, at the terminals (open circuit less I R)
    current: float                    # A, drawn from the pack
    consumed_mah: float               # mAh since start
    consumed_energy_j: float          # J since start
    remaining: float                  # -, charge left, 0..1
    open_circuit_voltage: float       # V


def rotor_electrical_power(thrust: np.ndarray, params: BatteryParams) -> float:
    """Electrical power [W] of rotors making ``thrust`` (n,) [N] in hover: the momentum-theory ideal
    induced power T^1.5 / sqrt(2 rho A) of each, over the propulsion efficiency."""
    disk_area = math.pi * params.rotor_diameter ** 2 / 4.0
    ideal = np.sum(np.maximum(thrust, 0.0) ** 1.5) / math.sqrt(2.0 * params.air_density * disk_area)
    return float(ideal) / params.propulsion_efficiency


class BatteryModel:
    """The pack's state, advanced by :meth:`update`."""

    def __init__(self, params: BatteryParams) -> None:
        self.params = params
        self.consumed_mah = 0.0
        self.consumed_energy_j = 0.0
        self.state = self._state(np.zeros(0))

    def open_circuit_voltage(self, remaining: float) -> float:
        p = self.params
        return p.cells * (p.cell_voltage_empty + (p.cell_voltage_full - p.cell_voltage_empty) * remaining)

    def _remaining(self) -> float:
        return min(1.0, max(0.0, 1.0 - self.consumed_mah / self.params.capacity_mah))

    def current_for(self, thrust: np.ndarray, ocv: float) -> float:
        """The pack's current [A] when the rotors make ``thrust`` at open-circuit voltage ``ocv``: the
        avionics' current plus the motors' I_m, which delivers their power P at the terminals,
        P = (V_oc - (I_a + I_m) R) I_m (the smaller root; past the pack's maximum power, its current)."""
        p = self.params
        r, power = p.internal_resistance, rotor_electrical_power(thrust, p)
        v0 = ocv - p.avionics_current * r
        motor = (v0 - math.sqrt(max(0.0, v0 * v0 - 4.0 * r * power))) / (2.0 * r)
        return p.avionics_current + motor

    def _state(self, thrust: np.ndarray) -> BatteryState:
        remaining = self._remaining()
        ocv = self.open_circuit_voltage(remaining)
        current = self.current_for(thrust, ocv)
        return BatteryState(ocv - current * self.params.internal_resistance, current, self.consumed_mah,
                            self.consumed_energy_j, remaining, ocv)

    def update(self, motor_thrust: np.ndarray, dt: float) -> BatteryState:
        """Draw the current of the last state for ``dt`` [s], then the state now, for ``motor_thrust``."""
        if dt > 0:
            last = self.state
            self.consumed_mah += last.current * dt * MAH_PER_AMPERE_SECOND
            self.consumed_energy_j += last.voltage * last.current * dt
        self.state = self._state(motor_thrust)
        return self.state


__all__ = ["BatteryParams", "BatteryState", "BatteryModel", "rotor_electrical_power"]

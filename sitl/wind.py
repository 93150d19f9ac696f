"""Wind on the plant: steady wind, Dryden turbulence (MIL-F-8785C), 1-cosine gusts, and the
vehicle's aerodynamic drag (linear rotor drag + quadratic body drag). Plant side only.

Dryden (MIL-F-8785C, MIL-HDBK-1797), one-sided PSDs in temporal frequency w [rad/s] for a frozen
field carried past the vehicle at speed V (Taylor's hypothesis; each integrates to sigma^2):

    Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2   (w the same)

realized as white noise through H_u(s) = sigma_u sqrt(2 L_u/(pi V)) / (1 + T_u s) and
H_v(s) = sigma_v sqrt(L_v/(pi V)) (1 + sqrt(3) T_v s) / (1 + T_v s)^2 (T = L / V), discretized
exactly at the loop rate (matrix exponential, Van Loan's noise covariance), so the sampled process
has the continuous autocorrelation at every sample. Low-altitude scales and intensities
(h < 1000 ft, in feet): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2, sigma_w = 0.1 W20,
sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4. Turbulence axes u, v, w: along the mean
wind, across it, vertical (world z).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import expm

from flightstack.vehicle.params import VehicleParams

from sitl.sensors import SensorConfigError, config_value, load_preset_toml

WIND_PRESETS = ("none", "light", "moderate", "gust")
FT = 0.3048                      # m per ft
AIR_DENSITY = 1.225              # kg/m^3, ISA sea level


class WindConfigError(SensorConfigError):
    """A wind file that cannot be used."""


@dataclass(frozen=True)
class Gust:
    start_s: float
    duration_s: float
    amplitude: np.ndarray        # (3,) m/s, world: peak of the 1-cosine gust


@dataclass(frozen=True)
class WindSpec:
    name: str
    steady: np.ndarray = field(default_factory=lambda: np.zeros(3))   # (3,) m/s, world
    w20: float = 0.0             # m/s, wind speed at 20 ft (sets the turbulence intensity; 0: none)
    altitude: float = 3.0        # m, for the low-altitude scale lengths
    min_airspeed: float = 1.0    # m/s, V of the Dryden forms when the mean wind is weaker
    gusts: tuple[Gust, ...] = ()


def dryden_scales(altitude_m: float, w20: float) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_u, sigma_v, sigma_w) [m/s] and (L_u, L_v, L_w) [m], MIL-F-8785C low altitude."""
    h = max(altitude_m / FT, 10.0)               # ft; the forms start at 10 ft
    k = 0.177 + 0.000823 * h
    L_w, L_uv = h * FT, h / k ** 1.2 * FT
    sigma_w = 0.1 * w20
    sigma_uv = sigma_w / k ** 0.4
    return np.array([sigma_uv, sigma_uv, sigma_w]), np.array([L_uv, L_uv, L_w])


def dryden_psd(omega: np.ndarray, sigma: float, L: float, V: float, longitudinal: bool) -> np.ndarray:
    """One-sided Dryden PSD [(m/s)^2 / (rad/s)] at temporal frequencies omega [rad/s]."""
    x = (L * omega / V) ** 2
    if longitudinal:
        return sigma ** 2 * (2 * L / (np.pi * V)) / (1 + x)
    return sigma ** 2 * (L / (np.pi * V)) * (1 + 3 * x) / (1 + x) ** 2


class DrydenAxis:
    """One turbulence component: exactly discretized shaping filter driven by seeded white noise."""

    def __init__(self, sigma: float, L: float, V: float, dt: float, longitudinal: bool,
                 rng: np.random.Generator) -> None:
        T = L / V
        if longitudinal:            # H = K / (1 + T s)
            K = sigma * np.sqrt(2 * L / (np.pi * V))
            A, B, C = np.array([[-1 / T]]), np.array([[K / T]]), np.array([[1.0]])
        else:                       # H = K (1 + sqrt3 T s) / (1 + T s)^2, controllable canonical form
            K = sigma * np.sqrt(L / (np.pi * V))
            A = np.array([[0.0, 1.0], [-1 / T ** 2, -2 / T]])
            B = np.array([[0.0], [K / T ** 2]])
            C = np.array([[1.0, np.sqrt(3) * T]])
        # Unit white noise of the one-sided-PSD convention: intensity pi (two-sided, rad/s).
        n = A.shape[0]
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n], M[:n, n:], M[n:, n:] = -A, np.pi * B @ B.T, A.T
        E = expm(M * dt)
        self.Ad = E[n:, n:].T
        Qd = self.Ad @ E[:n, n:]
        self.chol = np.linalg.cholesky(0.5 * (Qd + Qd.T) + 1e-300 * np.eye(n))
        self.C = C
        # Start in the stationary distribution: solve P = Ad P Ad^T + Qd.
        P = np.linalg.solve(np.eye(n * n) - np.kron(self.Ad, self.Ad), Qd.ravel()).reshape(n, n)
        self.x = np.linalg.cholesky(0.5 * (P + P.T) + 1e-300 * np.eye(n)) @ rng.standard_normal(n)
        self.rng = rng

    def step(self) -> float:
        y = float(self.C[0] @ self.x)
        self.x = self.Ad @ self.x + self.chol @ self.rng.standard_normal(self.x.size)
        return y


@dataclass(frozen=True)
class DragModel:
    """Aerodynamic drag of the vehicle (vehicle data, ``[aerodynamics]`` of its TOML file)."""

    rotor_drag: np.ndarray       # (3,) N s/m, body: linear in the body-frame airspeed
    body_drag_area: float        # m^2, C_D A of the body: quadratic in the airspeed

    def force_world(self, R: np.ndarray, air_velocity: np.ndarray) -> np.ndarray:
        """Drag [N, world] for the vehicle's velocity relative to the air (world)."""
        linear = R @ (self.rotor_drag * (R.T @ air_velocity))
        quadratic = 0.5 * AIR_DENSITY * self.body_drag_area * np.linalg.norm(air_velocity) * air_velocity
        return -(linear + quadratic)


def load_drag(vehicle: VehicleParams) -> DragModel:
    """The [aerodynamics] table of the vehicle's TOML file (each value { value, unit, source })."""
    try:
        doc = tomllib.loads(Path(vehicle.source).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        doc = {}
    aero = doc.get("aerodynamics")
    if aero is None:
        raise WindConfigError(f"vehicle {vehicle.name}: no [aerodynamics] table (rotor_drag, body_drag_area)")
    where = f"{Path(vehicle.source).name}:aerodynamics"
    return DragModel(config_value(aero, "rotor_drag", where, (3,)), config_value(aero, "body_drag_area", where))


def load_wind_spec(name_or_path: str) -> WindSpec:
    """A preset (none, light, moderate, gust) or a TOML file: [steady], [turbulence], [[gust]]."""
    try:
        return _load_wind_spec(name_or_path)
    except WindConfigError:
        raise
    except SensorConfigError as exc:          # a { value, unit, source } entry that does not parse
        raise WindConfigError(str(exc)) from None


def _load_wind_spec(name_or_path: str) -> WindSpec:
    if name_or_path == "none":
        return WindSpec("none")
    path, doc = load_preset_toml(name_or_path, WIND_PRESETS, "wind_", "wind", WindConfigError)
    name = path.stem
    steady = config_value(doc.get("steady", {}), "velocity", f"{name}:steady", (3,)) if "steady" in doc else np.zeros(3)
    turb = doc.get("turbulence")
    w20 = altitude = 0.0
    min_airspeed = 1.0
    if turb is not None:
        w20 = config_value(turb, "w20", f"{name}:turbulence")
        altitude = config_value(turb, "altitude", f"{name}:turbulence")
        if "min_airspeed" in turb:
            min_airspeed = config_value(turb, "min_airspeed", f"{name}:turbulence")
        if w20 < 0 or altitude <= 0 or min_airspeed <= 0:
            raise WindConfigError(f"{name}:turbulence: w20 >= 0, altitude > 0 and min_airspeed > 0 needed")
    gusts = []
    for i, g in enumerate(doc.get("gust", [])):
        where = f"{name}:gust[{i}]"
        gust = Gust(config_value(g, "start_s", where), config_value(g, "duration_s", where), config_value(g, "amplitude", where, (3,)))
        if gust.duration_s <= 0 or gust.start_s < 0:
            raise WindConfigError(f"{where}: start_s >= 0 and duration_s > 0 needed")
        gusts.append(gust)
    return WindSpec(name, steady, w20, altitude if turb is not None else 3.0, min_airspeed, tuple(gusts))


class WindField:
    """The air's velocity at the vehicle, one sample per tick (``step()``), and the drag it makes."""

    def __init__(self, spec: WindSpec, drag: DragModel, dt: float, seed: int = 0) -> None:
        self.spec, self.drag, self.dt = spec, drag, dt
        self.tick = 0
        self.sigma, self.length = dryden_scales(spec.altitude, spec.w20)
        mean = np.linalg.norm(spec.steady)
        self.airspeed = max(mean, spec.min_airspeed)
        # Turbulence axes: u along the mean wind (x if calm), v across it, w vertical.
        u = spec.steady.copy()
        u[2] = 0.0
        u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-9 else np.array([1.0, 0.0, 0.0])
        self.axes = np.column_stack([u, np.cross([0.0, 0.0, 1.0], u), [0.0, 0.0, 1.0]])
        rng = np.random.default_rng([seed, 0x57])
        self.turbulence = ([DrydenAxis(self.sigma[i], self.length[i], self.airspeed, dt, i == 0, rng)
                            for i in range(3)] if spec.w20 > 0 else [])
        self.velocity = spec.steady.copy()       # m/s, world, this tick's air velocity

    def step(self) -> np.ndarray:
        """Advance one tick; the air velocity [m/s, world] over it."""
        t = self.tick * self.dt
        v = self.spec.steady.copy()
        if self.turbulence:
            v += self.axes @ np.array([axis.step() for axis in self.turbulence])
        for g in self.spec.gusts:
            if g.start_s <= t < g.start_s + g.duration_s:
                v += 0.5 * g.amplitude * (1 - np.cos(2 * np.pi * (t - g.start_s) / g.duration_s))
        self.tick += 1
        self.velocity = v
        return v

    def force_world(self, R: np.ndarray, vehicle_velocity: np.ndarray) -> np.ndarray:
        """Drag [N, world] at this tick's air velocity."""
        return self.drag.force_world(R, vehicle_velocity - self.velocity)

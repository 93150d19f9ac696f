"""The attitude gains K_R, K_w for the gyro low-pass (IMU_GYRO_CUTOFF): a per-axis linear model of
the loop, its crossover and phase margin with the paper's gains and no filter, and the gains that
give the filtered loop the paper's phase margin back (docs/rate_filter.md).

    PYTHONPATH=. .venv/bin/python tools/tune_rate_loop.py [--cutoff HZ] [--vehicle NAME]

The model, one body axis, small angles, exact in discrete time for the loop as the SITL runs it
(one 2 ms tick; ``sitl.plant``: motors first, then the rigid body under the new thrust):

    motor   x_{k+1} = x_k + alpha (u_k - x_k), the torque over step k is x_{k+1}:
            M(z) = alpha z / (z - 1 + alpha), alpha = dt / tau (the vehicle's Euler motor model)
    body    w_{k+1} = w_k + dt tau_k / J;  theta_{k+1} = theta_k + dt (w_k + w_{k+1}) / 2:
            G_w(z) = (dt / J) / (z - 1),  G_theta(z) = G_w(z) dt (z + 1) / (2 (z - 1))
    control tau_k = -K_R theta_k - K_w F(z) w_k   (the sample of tick k acts on step k: the tick's delay)
    loop    L(z) = (K_R G_theta(z) + K_w F(z) G_w(z)) M(z),  F the gyro low-pass (1 without it)

The motors are asymmetric (slow rise, fast fall), and which time constant a torque change meets
depends on which motors rise: three motor models, all rising (tau_rise), all falling (tau_fall), and
half of each, M = (M_rise + M_fall) / 2. The margins are taken on the worst of the three (the
all-rising one is the binding case: the half-and-half model's margins were measured too optimistic
on the paper run, docs/rate_filter.md). The method:

1. the paper's gains, no filter: crossover w_c0 and phase margin PM0, worst case over the motor
   models (the reference);
2. with the filter the same crossover cannot keep PM0: a PD's phase lead is below 90 degrees, and
   the largest margin at w_c0 (K_R -> 0) is printed; so the phase margin is restored and the
   crossover given up:
3. K_R and K_w scaled by one factor s (the paper's K_w / K_R = 0.5 s kept, so the attitude error's
   time constant stays), the largest s <= 1 with worst-case PM(filtered, s K_R, s K_w) = PM0.

After a motor failure (the vehicle file's [failure_rate_loop]; docs/failures.md, "The rate loop
after a failure"): each loop (the paper's gains without the filter, the filtered gains with it)
scaled by the largest s <= 1 that gives its half-rising, half-falling motor model a phase margin of
FAILURE_PHASE_MARGIN_DEG (30 degrees, the textbook least margin). The paper's loop has 17.9 there
and is scaled; the filtered loop has 30.5 and keeps its gains.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, signal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.control.gyro_filter import lowpass2p_coefficients  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402

AXES = ("x", "y", "z")
#: the phase margin [deg] of the loop after a motor failure, on the nominal (half rising) motor model
FAILURE_PHASE_MARGIN_DEG = 30.0


@dataclass(frozen=True)
class Margins:
    crossover: float        # rad/s, the highest |L| = 1
    phase_margin: float     # deg
    gain_margin: float      # dB, at the first -180 deg crossing above the crossover (inf if none)


class AxisModel:
    """L(e^{j w dt}) of one axis on a frequency grid up to Nyquist."""

    def __init__(self, inertia: float, dt: float, alpha_rise: float, alpha_fall: float, points: int = 40000) -> None:
        self.dt = dt
        self.w = np.logspace(-1.0, np.log10(0.999 * np.pi / dt), points)
        z = np.exp(1j * self.w * dt)
        self.z = z
        self.g_rate = (dt / inertia) / (z - 1.0)
        self.g_angle = self.g_rate * dt * (z + 1.0) / (2.0 * (z - 1.0))
        motor = lambda a: a * z / (z - 1.0 + a)  # noqa: E731
        self.motors = {"nominal": 0.5 * (motor(alpha_rise) + motor(alpha_fall)),
                       "rise": motor(alpha_rise), "fall": motor(alpha_fall)}

    def lowpass(self, cutoff_hz: float) -> np.ndarray:
        b0, b1, b2, a1, a2 = lowpass2p_coefficients(1.0 / self.dt, cutoff_hz)
        z = self.z
        return (b0 * z * z + b1 * z + b2) / (z * z + a1 * z + a2)

    def loop(self, k_R: float, k_w: float, cutoff_hz: float, motor: str = "nominal") -> np.ndarray:
        return (k_R * self.g_angle + k_w * self.lowpass(cutoff_hz) * self.g_rate) * self.motors[motor]

    def margins(self, k_R: float, k_w: float, cutoff_hz: float, motor: str = "nominal") -> Margins:
        L = self.loop(k_R, k_w, cutoff_hz, motor)
        magnitude = np.abs(L)
        above = np.nonzero(magnitude >= 1.0)[0]
        if above.size == 0:
            return Margins(float("nan"), float("inf"), float("inf"))
        i = min(above[-1], self.w.size - 2)
        # linear interpolation of log |L| between the grid points around |L| = 1
        t = np.log(magnitude[i]) / (np.log(magnitude[i]) - np.log(magnitude[i + 1]))
        crossover = self.w[i] + t * (self.w[i + 1] - self.w[i])
        phase = np.unwrap(np.angle(L))
        pm = np.degrees(phase[i] + t * (phase[i + 1] - phase[i])) + 180.0
        pm = (pm + 180.0) % 360.0 - 180.0
        # gain margin: where the phase first falls below -180 deg (mod 360) above the crossover
        wrapped = (np.degrees(phase) + 180.0) % 360.0 - 180.0
        crossing = np.nonzero((np.sign(wrapped[i:-1]) != np.sign(wrapped[i + 1:])) & (np.abs(wrapped[i:-1]) > 90.0))[0]
        gm = float("inf") if crossing.size == 0 else -20.0 * np.log10(magnitude[i + crossing[0]])
        return Margins(float(crossover), float(pm), float(gm))

    def best_phase_margin_at(self, frequency: float, cutoff_hz: float, motor: str = "nominal") -> float:
        """The largest phase margin a PD can have with the crossover at ``frequency`` [rad/s]: K_R -> 0
        (the PD's lead at its 90 degree limit), in degrees."""
        j = int(np.argmin(np.abs(self.w - frequency)))
        L = (self.lowpass(cutoff_hz) * self.g_rate * self.motors[motor])[j]
        return float((np.degrees(np.angle(L)) + 360.0) % 360.0 - 180.0)


def worst_phase_margin(model: AxisModel, k_R: float, k_w: float, cutoff_hz: float,
                       motors: tuple[str, ...] | None = None) -> float:
    """The smallest phase margin [deg] over the motor models (``motors``; default all three)."""
    return min(model.margins(k_R, k_w, cutoff_hz, motor).phase_margin for motor in (motors or tuple(model.motors)))


def retune_scale(model: AxisModel, k_R: float, k_w: float, cutoff_hz: float, target_pm: float,
                 motors: tuple[str, ...] | None = None) -> float:
    """The largest factor s <= 1 on both gains for which the filtered loop's worst-case phase
    margin (over ``motors``, default all three) is ``target_pm`` (scanned down from 1, then
    bisected: far down, the crossover nears the PD's zero K_R / K_w and the margin falls again)."""
    shortfall = lambda s: worst_phase_margin(model, s * k_R, s * k_w, cutoff_hz, motors) - target_pm  # noqa: E731
    if shortfall(1.0) >= 0.0:
        return 1.0
    scales = np.geomspace(1.0, 0.01, 200)
    for high, low in zip(scales[:-1], scales[1:]):
        if shortfall(low) >= 0.0:
            return float(optimize.brentq(shortfall, low, high, xtol=1e-6))
    raise ValueError(f"no gain scale in [0.01, 1] restores a {target_pm:.1f} deg phase margin")


def failure_gains(model: AxisModel, k_R: float, k_w: float, cutoff_hz: float) -> tuple[float, float, float]:
    """(s, s K_R, s K_w): the loop after a motor failure (module docstring), rounded as the vehicle file holds them."""
    s = retune_scale(model, k_R, k_w, cutoff_hz, FAILURE_PHASE_MARGIN_DEG, motors=("nominal",))
    return s, round(s * k_R, 2), round(s * k_w, 2)


def _row(label: str, m: Margins) -> str:
    return (f"  {label:<34} w_c {m.crossover:7.1f} rad/s ({m.crossover / (2 * np.pi):5.1f} Hz)   "
            f"PM {m.phase_margin:6.1f} deg   GM {m.gain_margin:5.1f} dB")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cutoff", type=float, default=None,
                        help="IMU_GYRO_CUTOFF [Hz] (default: the vehicle file's [filtered_rate_loop] gyro_cutoff_hz, else 40)")
    parser.add_argument("--vehicle", default="omniocta")
    args = parser.parse_args(argv)
    vehicle = load_vehicle(args.vehicle)
    if args.cutoff is None:
        args.cutoff = vehicle.filtered_gyro_cutoff_hz if vehicle.filtered_gains is not None else 40.0
    fs = 1.0 / vehicle.dt
    # the flight stack's filter is scipy's Butterworth design (the tests check the response too)
    b, a = signal.butter(2, args.cutoff, fs=fs) if 0 < args.cutoff < fs / 2 else ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert np.allclose(np.r_[b, a[1:]], lowpass2p_coefficients(fs, args.cutoff))
    alpha_rise, alpha_fall = vehicle.motor_alphas()
    print(f"{vehicle.name}: dt {vehicle.dt * 1e3:g} ms, tau_rise {vehicle.tau_rise * 1e3:g} ms, "
          f"tau_fall {vehicle.tau_fall * 1e3:g} ms, IMU_GYRO_CUTOFF {args.cutoff:g} Hz")
    retuned_p, retuned_d = np.empty(3), np.empty(3)
    for axis in range(3):
        J = float(vehicle.inertia[axis, axis])
        model = AxisModel(J, vehicle.dt, alpha_rise, alpha_fall)
        # the reference: the vehicle's unfiltered gains ([controller]; the paper's, K_w = 0.5 K_R)
        k_R, k_w = vehicle.gains.attitude_p[axis], vehicle.gains.attitude_d[axis]
        print(f"\naxis {AXES[axis]}: J {J:g} kg m^2, paper K_R {k_R:g} N m/rad, K_w {k_w:g} N m s/rad")
        reference = model.margins(k_R, k_w, 0.0)
        target = worst_phase_margin(model, k_R, k_w, 0.0)
        for motor in model.motors:
            print(_row(f"paper gains, no filter, {motor} motor", model.margins(k_R, k_w, 0.0, motor)))
        for motor in model.motors:
            print(_row(f"paper gains, filter, {motor} motor", model.margins(k_R, k_w, args.cutoff, motor)))
        lost = np.degrees(-np.angle(model.lowpass(args.cutoff)[np.argmin(np.abs(model.w - reference.crossover))]))
        print(f"  the filter's phase at the paper's crossover: -{lost:.1f} deg; the best phase margin any PD has "
              f"there with the filter: {model.best_phase_margin_at(reference.crossover, args.cutoff):.1f} deg "
              f"(nominal motor; without the filter {reference.phase_margin:.1f})")
        print(f"  target: the paper loop's worst-case phase margin, {target:.1f} deg")
        s = retune_scale(model, k_R, k_w, args.cutoff, target)
        retuned_p[axis], retuned_d[axis] = round(s * k_R, 2), round(s * k_w, 2)
        print(f"  retuned: s = {s:.3f}, K_R {retuned_p[axis]:g}, K_w {retuned_d[axis]:g}")
        for motor in model.motors:
            print(_row(f"retuned, filter, {motor} motor",
                       model.margins(retuned_p[axis], retuned_d[axis], args.cutoff, motor)))
        print(_row("retuned, no filter, nominal motor", model.margins(retuned_p[axis], retuned_d[axis], 0.0)))
    print(f"\nattitude_p = {retuned_p.tolist()}   # N m/rad")
    print(f"attitude_d = {retuned_d.tolist()}   # N m s/rad")
    held = vehicle.filtered_gains
    in_file = held is not None and np.array_equal(held.attitude_p, retuned_p) and np.array_equal(held.attitude_d, retuned_d)
    if held is None:
        print("the vehicle file has no [filtered_rate_loop] table: add one with these gains")
    else:
        print(f"the vehicle file's [filtered_rate_loop] holds {'these' if in_file else 'other'} gains: attitude_p "
              f"{held.attitude_p.tolist()}, attitude_d {held.attitude_d.tolist()}")
    _failure_section(vehicle, alpha_rise, alpha_fall, args.cutoff, retuned_p, retuned_d)
    return 0


def _failure_section(vehicle, alpha_rise: float, alpha_fall: float, cutoff: float, filtered_p: np.ndarray,
                     filtered_d: np.ndarray) -> None:
    """Print the [failure_rate_loop] gains, and whether the vehicle file holds them."""
    print(f"\nafter a motor failure: {FAILURE_PHASE_MARGIN_DEG:g} deg phase margin on the nominal motor model")
    found = {"attitude_p": [], "attitude_d": [], "filtered_attitude_p": [], "filtered_attitude_d": []}
    for axis in range(3):
        model = AxisModel(float(vehicle.inertia[axis, axis]), vehicle.dt, alpha_rise, alpha_fall)
        for prefix, k_R, k_w, cut in (("", vehicle.gains.attitude_p[axis], vehicle.gains.attitude_d[axis], 0.0),
                                      ("filtered_", filtered_p[axis], filtered_d[axis], cutoff)):
            s, p, d = failure_gains(model, k_R, k_w, cut)
            found[f"{prefix}attitude_p"].append(float(p))
            found[f"{prefix}attitude_d"].append(float(d))
            before = model.margins(k_R, k_w, cut, "nominal").phase_margin
            after = model.margins(p, d, cut, "nominal")
            print(f"  axis {AXES[axis]} {'filtered' if prefix else 'unfiltered'}: PM {before:5.1f} -> "
                  f"{after.phase_margin:5.1f} deg (s = {s:.3f}; all rising {model.margins(p, d, cut, 'rise').phase_margin:.1f}), "
                  f"K_R {p:g}, K_w {d:g}, crossover {after.crossover:.1f} rad/s")
    print("[failure_rate_loop]")
    for key, values in found.items():
        print(f"{key} = {values}")
    holds = all(held is not None and np.array_equal(held.attitude_p, found[f"{prefix}attitude_p"])
                and np.array_equal(held.attitude_d, found[f"{prefix}attitude_d"])
                for held, prefix in ((vehicle.failure_gains, ""), (vehicle.filtered_failure_gains, "filtered_")))
    print(f"the vehicle file's [failure_rate_loop] holds {'these' if holds else 'other'} gains")


if __name__ == "__main__":
    sys.exit(main())

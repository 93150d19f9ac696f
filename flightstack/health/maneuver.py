"""Recovery maneuvers: the turn after a motor failure in hover, optimized offline and flown with
time-varying LQR (docs/failures.md, "Recovery maneuvers").

The shaped turn of the feasible-attitude recovery (``recovery.py``) asks the attitude loop for a
smooth rotation that the motors left may not be able to make: with motor 3 off at level, the seven
left cannot hold the weight without 6.5 N m of torque, the vehicle tumbles at once, and no rate,
acceleration and jerk limit fixes that. A turn that the motors *can* make exists (the least
excursion of motor 3's is 5 cm), but finding it is an optimal control problem over the rigid body
and the asymmetric motors, seconds of IPOPT: too slow for the loop, fine offline. So:

* **offline** (``maneuver_design.py``, ``python -m sitl maneuvers``): for each failure set whose
  level hover is infeasible, from the vehicle's level hover at the instant the motors stop, the turn
  of least position excursion that ends at rest at the recovery's attitude; then the time-varying LQR
  gains along it on the loop's own discrete model (the plant's equations). Stored with the vehicle
  (``omniocta.maneuvers.npz``), keyed by what they depend on;
* **in flight** (``ManeuverTracker``): when a failure is known and the vehicle is near level hover
  (``MANEUVER_START_*``), the maneuver is placed at the vehicle's position and heading (a level hover
  is symmetric in both) and flown: the command is the maneuver's plus K(t) times the error state.
  The recovery's reference follows the maneuver, so the controller's integrators and the logs see the
  turn. At the end the vehicle is at rest at the recovery attitude, and the recovery's hold goes on
  from there. If tracking is lost (``MANEUVER_ABORT_*``), the shaped recovery takes over.

The error state (``error_state``): position, velocity (world), attitude log(R_ref^T R) (body),
body rate and the working motors' thrust errors, 12 + w values for w working motors.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightstack.allocation.mbno import MBNOAllocator
from flightstack.messages import Reference, StateEstimate
from flightstack.model.equations import so3_log
from flightstack.model.frames import euler_zyx, quaternion_to_rotation
from flightstack.navigation.poses import level_attitude
from flightstack.vehicle.params import VehicleParams

#: a maneuver starts only near the state it was designed from (placed at the vehicle's position and
#: heading): the up directions within this, and body rates and velocity within these of its start's
MANEUVER_START_TILT_RAD = np.radians(5.0)
MANEUVER_START_RATE_RADPS = 2.0
MANEUVER_START_SPEED_MPS = 0.5
#: the states a failure in hover is known in: told at once (level hover, at rest), or found by the
#: residual detector FD_MOT_TTRI later, the vehicle already turning (``python -m sitl maneuvers``
#: flies the stack to that tick to find the state)
VARIANTS = ("known", "detected")
#: tracking is lost past these: the shaped recovery takes over from the state then
MANEUVER_ABORT_ANGLE_RAD = np.radians(30.0)
MANEUVER_ABORT_POSITION_M = 1.0
#: what the stored maneuvers were designed with: a change of the method changes it (and the keys)
DESIGN_VERSION = "ocp-tvlqr-1"
#: the stored file beside a vehicle file: <vehicle>.maneuvers.npz
LIBRARY_SUFFIX = ".maneuvers.npz"


@dataclass(frozen=True)
class Turn:
    """The optimizer's turn at its knots (``maneuver_design.solve_turn``): what is stored."""

    failed: tuple[int, ...]          # 0-based motors
    working: np.ndarray              # (w,) int
    dt: float                        # s, the interval between knots
    state: np.ndarray                # (13 + w, N + 1): p, v (world), q (w, x, y, z), body rate, working thrusts
    thrust_rate: np.ndarray          # (w, N) N/s, held over each interval


@dataclass(frozen=True)
class RecoveryManeuver:
    """A turn from level hover at the origin, heading 0, sampled at the loop's ticks j = 0..n.

    Tick 0 is the tick the failure is known: the working motors' thrusts are the level hover's, the
    failed ones' zero. ``command[j]`` is sent at tick j; ``gains[j // gain_stride]`` (w, 12 + w) maps
    the error state at tick j to the working motors' command correction (u = u_ff - K e).
    """

    failed: tuple[int, ...]          # 0-based motors
    working: np.ndarray              # (w,) int: the motors the gains act on
    dt: float                        # s, the loop's period
    position: np.ndarray             # (n+1, 3) m, world (ENU), relative to the start
    velocity: np.ndarray             # (n+1, 3) m/s
    attitude: np.ndarray             # (n+1, 3, 3) body to world
    angular_velocity: np.ndarray     # (n+1, 3) rad/s, body
    thrust: np.ndarray               # (n+1, rotors) N, the motors' actual thrust
    command: np.ndarray              # (n, rotors) N, the command that makes it
    gains: np.ndarray                # (ceil(n / gain_stride), w, 12 + w)
    gain_stride: int = 1             # ticks each gain is held

    @property
    def ticks(self) -> int:
        return self.command.shape[0]

    @property
    def excursion(self) -> float:
        """m: the largest distance from the start along the maneuver."""
        return float(np.linalg.norm(self.position, axis=1).max())

    @property
    def final_attitude(self) -> np.ndarray:
        return self.attitude[-1]

    def gain(self, j: int) -> np.ndarray:
        return self.gains[j // self.gain_stride]


def sample(vehicle: VehicleParams, turn: Turn, gains: np.ndarray | None = None, gain_stride: int = 1) -> RecoveryManeuver:
    """The turn at the loop's ticks: the state linear between knots (the thrust rate is held over each
    interval, so the thrust is exact), and the command that makes the thrust rate on the loop's motor
    (u + tau du, tau by the rate's sign). ``gains`` empty unless given."""
    n = vehicle.rotor_count
    intervals = turn.thrust_rate.shape[1]
    ticks = int(round(turn.dt * intervals / vehicle.dt))
    t = np.arange(ticks + 1) * vehicle.dt
    k = np.minimum((t / turn.dt + 1e-9).astype(int), intervals - 1)
    f = (t / turn.dt - k)[:, None]
    x = (1 - f) * turn.state[:, k].T + f * turn.state[:, k + 1].T        # (ticks + 1, 13 + w)
    thrust = np.zeros((ticks + 1, n))
    thrust[:, turn.working] = x[:, 13:]
    rate = np.zeros((ticks, n))
    rate[:, turn.working] = turn.thrust_rate[:, k[:-1]].T
    tau = np.where(rate >= 0.0, vehicle.tau_rise, vehicle.tau_fall)
    command = np.clip(thrust[:-1] + tau * rate, vehicle.thrust_min, vehicle.thrust_max)
    command[:, list(turn.failed)] = 0.0
    attitude = np.array([quaternion_to_rotation(q) for q in x[:, 6:10]])      # normalized first
    if gains is None:
        gains = np.zeros((0, len(turn.working), 12 + len(turn.working)))
    return RecoveryManeuver(tuple(turn.failed), turn.working, vehicle.dt, x[:, 0:3], x[:, 3:6], attitude,
                            x[:, 10:13], thrust, command, gains, gain_stride)


def error_state(maneuver: RecoveryManeuver, j: int, position: np.ndarray, velocity: np.ndarray,
                attitude: np.ndarray, angular_velocity: np.ndarray, thrust: np.ndarray) -> np.ndarray:
    """(12 + w,) the state's error from the maneuver's at tick j, all in the maneuver's frame."""
    R_ref = maneuver.attitude[j]
    return np.concatenate([position - maneuver.position[j], velocity - maneuver.velocity[j],
                           so3_log(np.ascontiguousarray(R_ref.T @ attitude)),
                           angular_velocity - maneuver.angular_velocity[j],
                           (thrust - maneuver.thrust[j])[maneuver.working]])


def placement(maneuver: RecoveryManeuver, estimate: StateEstimate) -> tuple[np.ndarray, np.ndarray]:
    """(heading H, origin o): the maneuver's frame placed so that its start has the vehicle's position
    and heading (world = o + H x). A state in hover is the same up to both (gravity is along z)."""
    H = level_attitude(euler_zyx(estimate.attitude)[2] - euler_zyx(maneuver.attitude[0])[2])
    return H, np.asarray(estimate.position, float) - H @ maneuver.position[0]


def start_mismatch(maneuver: RecoveryManeuver, estimate: StateEstimate) -> tuple[float, float, float]:
    """(angle between the up directions [rad], body-rate error [rad/s], velocity error [m/s]) of the
    state against the maneuver's start, placed there."""
    H, _ = placement(maneuver, estimate)
    # the up directions in the body, R^T e3: the third rows (a heading H changes neither)
    up = np.clip(estimate.attitude[2] @ maneuver.attitude[0][2], -1.0, 1.0)
    return (float(np.arccos(up)), float(np.linalg.norm(estimate.angular_velocity - maneuver.angular_velocity[0])),
            float(np.linalg.norm(H.T @ estimate.velocity - maneuver.velocity[0])))


def can_start(maneuver: RecoveryManeuver, estimate: StateEstimate) -> bool:
    """Whether the state is near enough the maneuver's start (``MANEUVER_START_*``)."""
    angle, rate, speed = start_mismatch(maneuver, estimate)
    return angle < MANEUVER_START_TILT_RAD and rate < MANEUVER_START_RATE_RADPS and speed < MANEUVER_START_SPEED_MPS


class ManeuverTracker:
    """Flies one maneuver, placed at the vehicle's position and heading (``placement``). ``active``
    until it ends or tracking is lost."""

    def __init__(self, maneuver: RecoveryManeuver, tick: int, estimate: StateEstimate) -> None:
        self.maneuver = maneuver
        self.start_tick = tick
        self.heading, self.origin = placement(maneuver, estimate)     # maneuver frame -> world
        self.active = True
        self.lost = False

    def index(self, tick: int) -> int:
        return tick - self.start_tick

    def end_attitude(self) -> np.ndarray:
        """The world attitude the maneuver ends at."""
        return self.heading @ self.maneuver.final_attitude

    def _local(self, estimate: StateEstimate) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H = self.heading
        return H.T @ (estimate.position - self.origin), H.T @ estimate.velocity, H.T @ estimate.attitude

    def update(self, tick: int, estimate: StateEstimate) -> None:
        """Ends the maneuver at its last tick, or when the state is too far from it."""
        j = self.index(tick)
        if not self.active:
            return
        if j >= self.maneuver.ticks:
            self.active = False
            return
        p, v, R = self._local(estimate)
        m = self.maneuver
        angle = np.linalg.norm(so3_log(np.ascontiguousarray(m.attitude[j].T @ R)))
        if angle > MANEUVER_ABORT_ANGLE_RAD or np.linalg.norm(p - m.position[j]) > MANEUVER_ABORT_POSITION_M:
            self.active = False
            self.lost = True

    def reference(self, tick: int, idle: bool = False) -> Reference:
        """The maneuver's pose and rates at the tick, in the world (the controller's reference)."""
        m, H = self.maneuver, self.heading
        j = min(max(self.index(tick), 0), m.ticks)
        k = min(j, m.ticks - 1)
        acceleration = (m.velocity[k + 1] - m.velocity[k]) / m.dt
        angular_acceleration = (m.angular_velocity[k + 1] - m.angular_velocity[k]) / m.dt
        return Reference(self.origin + H @ m.position[j], H @ m.velocity[j], H @ acceleration,
                         H @ m.attitude[j], m.angular_velocity[j].copy(), angular_acceleration, idle)

    def command(self, tick: int, estimate: StateEstimate) -> np.ndarray | None:
        """(rotors,) N: the maneuver's command with the LQR correction (None once it is over)."""
        j = self.index(tick)
        m = self.maneuver
        if not self.active or not 0 <= j < m.ticks:
            return None
        p, v, R = self._local(estimate)
        e = error_state(m, j, p, v, R, estimate.angular_velocity, estimate.motor_thrust)
        command = m.command[j].copy()
        command[m.working] -= m.gain(j) @ e
        return command


# ------------------------------------------------------------------------------------------------
# The library: the maneuvers of a vehicle, on disk beside its file
# ------------------------------------------------------------------------------------------------
def level_hover_thrust(vehicle: VehicleParams) -> np.ndarray:
    """(rotors,) N: the default allocator's (MBNO's) level hover, where a failure in hover finds the motors."""
    return MBNOAllocator(vehicle).allocate(vehicle.hover_wrench_body()).thrust


def library_key(vehicle: VehicleParams, hover_thrust: np.ndarray) -> str:
    """The hash of what a maneuver depends on: the vehicle's dynamics, motors, bounds, loop period
    and the hover it starts from, and the design method's version."""
    h = hashlib.sha1(DESIGN_VERSION.encode())
    for array in (vehicle.allocation_matrix, vehicle.thrust_min, vehicle.thrust_max, vehicle.inertia, hover_thrust):
        h.update(np.ascontiguousarray(array, dtype=float).round(9).tobytes())
    h.update(repr((round(vehicle.mass, 9), round(vehicle.gravity, 9), round(vehicle.dt, 12),
                   tuple(round(a, 12) for a in vehicle.motor_alphas()))).encode())
    return h.hexdigest()[:20]


def library_path(vehicle: VehicleParams) -> Path | None:
    """<vehicle file>.maneuvers.npz, or None for a vehicle not read from a file."""
    source = Path(str(vehicle.source))
    return source.with_suffix(LIBRARY_SUFFIX) if source.suffix == ".toml" else None


@dataclass
class StoredManeuver:
    """What the library keeps of a maneuver: the turn, and its gains every ``gain_stride`` ticks."""

    turn: Turn
    gains: np.ndarray                # (ceil(n / gain_stride), w, 12 + w)
    gain_stride: int


@dataclass
class ManeuverLibrary:
    """The stored maneuvers by failure set and variant (``VARIANTS``), and the key they were designed
    for. ``get`` gives one at the loop's ticks (sampled on first use)."""

    key: str
    hover_thrust: np.ndarray                             # (rotors,) N, the level hover they start from
    stored: dict[tuple[tuple[int, ...], str], StoredManeuver]
    vehicle: VehicleParams | None = None                 # the loop's (sampling needs its period and motors)

    def __post_init__(self) -> None:
        self._sampled: dict[tuple[tuple[int, ...], str], RecoveryManeuver] = {}

    def __len__(self) -> int:
        return len(self.stored)

    def failure_sets(self, variant: str = "known") -> list[tuple[int, ...]]:
        return sorted(failed for failed, v in self.stored if v == variant)

    def get(self, failed: tuple[int, ...], variant: str = "known") -> RecoveryManeuver | None:
        key = (tuple(failed), variant)
        if key not in self.stored or self.vehicle is None:
            return None
        if key not in self._sampled:
            entry = self.stored[key]
            self._sampled[key] = sample(self.vehicle, entry.turn, entry.gains, entry.gain_stride)
        return self._sampled[key]

    def sample_all(self) -> None:
        """Sample every stored maneuver now (a served vehicle's boot thread: not the loop's, at a failure)."""
        for failed, variant in list(self.stored):
            self.get(failed, variant)

    def start(self, failed: tuple[int, ...], estimate: StateEstimate) -> RecoveryManeuver | None:
        """The set's maneuver whose start the state is nearest (body rates first), if it can start there."""
        candidates = [m for m in (self.get(failed, v) for v in VARIANTS) if m is not None and can_start(m, estimate)]
        return min(candidates, key=lambda m: start_mismatch(m, estimate)[1], default=None)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"key": np.array(self.key), "hover_thrust": self.hover_thrust}
        for (failed, variant), entry in self.stored.items():
            tag = f"{variant}-m" + "_".join(str(i) for i in failed)
            arrays[f"{tag}.working"] = entry.turn.working
            arrays[f"{tag}.dt"] = np.array(entry.turn.dt)
            arrays[f"{tag}.state"] = entry.turn.state
            arrays[f"{tag}.thrust_rate"] = entry.turn.thrust_rate
            # half precision: 3 significant digits of a feedback gain are plenty, and the file is a third
            arrays[f"{tag}.gains"] = entry.gains.astype(np.float16)
            arrays[f"{tag}.gain_stride"] = np.array(entry.gain_stride)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path, vehicle: VehicleParams | None = None) -> "ManeuverLibrary":
        with np.load(path) as data:
            tags = sorted({name.split(".")[0] for name in data.files if "-m" in name})
            stored = {}
            for tag in tags:
                variant, motors = tag.split("-m")
                failed = tuple(int(i) for i in motors.split("_"))
                turn = Turn(failed, np.array(data[f"{tag}.working"], dtype=int), float(data[f"{tag}.dt"]),
                            np.array(data[f"{tag}.state"], float), np.array(data[f"{tag}.thrust_rate"], float))
                stored[(failed, variant)] = StoredManeuver(turn, np.array(data[f"{tag}.gains"], float),
                                                int(data[f"{tag}.gain_stride"]))
            return cls(str(data["key"]), np.array(data["hover_thrust"], dtype=float), stored, vehicle)

    @classmethod
    def for_vehicle(cls, vehicle: VehicleParams, path: str | Path | None = None) -> tuple["ManeuverLibrary | None", str]:
        """The vehicle's stored library and a sentence on it; None if there is none, or it was designed
        for other values than the vehicle's (then the sentence says to run ``python -m sitl maneuvers``)."""
        path = Path(path) if path is not None else library_path(vehicle)
        if path is None or not path.exists():
            return None, "no recovery maneuvers stored for this vehicle (python -m sitl maneuvers designs them)"
        try:
            library = cls.load(path, vehicle)
        except (OSError, KeyError, ValueError) as exc:
            return None, f"recovery maneuvers in {path.name} unreadable ({exc}): not used"
        # the key holds the stored hover; that it is this vehicle's level hover is checked by its wrench
        # (the allocator's own would compile its kernels here, at a served vehicle's boot)
        hover = library.hover_thrust
        if (library.key != library_key(vehicle, hover) or hover.shape != (vehicle.rotor_count,)
                or not np.allclose(vehicle.allocation_matrix @ hover, vehicle.hover_wrench_body(), atol=1e-6)):
            return None, (f"recovery maneuvers in {path.name} were designed for other vehicle values: not used "
                          "(python -m sitl maneuvers designs them again)")
        return library, f"{len(library)} recovery maneuvers from {path.name}"

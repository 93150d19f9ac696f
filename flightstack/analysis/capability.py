"""Capability of a vehicle with failed motors: what the working rotors can still do (issue 14).

Pure math, no runtime wiring. For the allocation matrix A (6, n), per-motor thrust bounds and a set
of failed motors (bounds [0, 0]) it computes

- the rank of A over the working motors and the dimension of its nullspace;
- whether the hover wrench at an attitude R (gravity compensated, zero torque) is attainable, and
  with which margins (``HoverCheck``);
- a survey over attitudes: where hover is attainable, as a fraction of all attitudes
  (``AttitudeSurvey``);
- the attainable wrench along each body axis, around hover and from zero (``AxisReach``);
- all of it for the healthy vehicle, every single and every pair of failures (``analyze_all``).

Every question is a linear program over the box of thrusts, solved by HiGHS
(``scipy.optimize.linprog``); many rays share one block-diagonal LP so that a survey is one solve.
Definitions, the method and the measured OmniOcta table: docs/capability.md.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse
from scipy.spatial.transform import Rotation

from flightstack.model import equations
from flightstack.vehicle.params import DEFAULT_VEHICLE, VehicleParams, load_vehicle

#: Singular values below this fraction of the largest count as zero (the loader's rank test).
RANK_TOL = 1e-9
#: Hover counts as attainable when the best allocation violates no bound by more than this [N]
#: (HiGHS's primal feasibility tolerance is 1e-7 on these O(10 N) numbers).
HEADROOM_TOL = 1e-6
#: ... and, for the survey, when the zero-torque thrust along the hover direction reaches the weight
#: to this relative tolerance [-].
THRUST_RATIO_TOL = 1e-6
#: Default spacing of the roll/pitch survey grid [deg]; 10 deg gives 614 distinct attitudes.
DEFAULT_ATTITUDE_STEP_DEG = 10.0
#: Failure sets of ``analyze_all``: up to this many failed motors at once (every single and pair).
DEFAULT_MAX_FAILED = 2
#: The eight corners of the unit box of extra force (or torque) around hover.
BOX_CORNERS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
WORLD_UP = np.array([0.0, 0.0, 1.0])
AXIS_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


class CapabilityError(ValueError):
    """A bad input to the capability analysis (motor index, bounds, attitude, grid step)."""


class Survivability(IntEnum):
    """What a failure set leaves of hover, over the surveyed attitudes."""

    EVERY_ATTITUDE = 0     # hover attainable at every surveyed attitude
    LEVEL = 1              # attainable level (R = I), but not at every attitude
    TILTED_ONLY = 2        # not level: the vehicle must tilt to one of the attitudes that remain
    NOWHERE = 3            # at no surveyed attitude: not survivable in hover


# --------------------------------------------------------------------------------------------
# Inputs: the allocation problem with failed motors
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ActuatorSet:
    """A (6, n), per-motor bounds with the failed motors' set to [0, 0], and the weight to hold."""

    allocation_matrix: np.ndarray    # (6, n) [N -> N, N m]
    lower: np.ndarray                # (n,) N
    upper: np.ndarray                # (n,) N
    failed: tuple[int, ...]          # 0-based motor indices, sorted
    weight: float                    # m g [N]
    working: np.ndarray = field(init=False)   # (n,) bool: not failed and upper > lower
    rank: int = field(init=False)             # rank of A over the working motors
    nullspace_dim: int = field(init=False)    # working motors - rank

    def __post_init__(self) -> None:
        failed = list(self.failed)
        if np.any(self.lower[failed] != 0.0) or np.any(self.upper[failed] != 0.0):
            raise CapabilityError("a failed motor's bounds must be [0, 0]")
        working = self.upper > self.lower          # a motor fixed at one thrust controls nothing
        object.__setattr__(self, "working", working)
        columns = self.allocation_matrix[:, working]
        singular = np.linalg.svd(columns, compute_uv=False) if columns.size else np.zeros(0)
        rank = int(np.sum(singular > RANK_TOL * max(1.0, singular.max(initial=0.0))))
        object.__setattr__(self, "rank", rank)
        object.__setattr__(self, "nullspace_dim", int(working.sum()) - rank)

    @property
    def motor_count(self) -> int:
        return self.allocation_matrix.shape[1]

    @classmethod
    def from_vehicle(cls, vehicle: VehicleParams, failed: tuple[int, ...] | list[int] = (),
                     lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> "ActuatorSet":
        """The vehicle's A and bounds (or the given ones), with the failed motors (0-based) at [0, 0]."""
        n = vehicle.rotor_count
        lower = np.array(vehicle.thrust_min if lower is None else lower, dtype=float)
        upper = np.array(vehicle.thrust_max if upper is None else upper, dtype=float)
        if lower.shape != (n,) or upper.shape != (n,):
            raise CapabilityError(f"thrust bounds: expected {n} values each, got {lower.shape} and {upper.shape}")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))) or np.any(lower > upper):
            raise CapabilityError("thrust bounds: need finite lower <= upper for every motor")
        failed = tuple(sorted(set(int(i) for i in failed)))
        bad = [i for i in failed if not 0 <= i < n]
        if bad:
            raise CapabilityError(f"motor {bad[0] + 1} does not exist: the vehicle has motors 1..{n}")
        lower[list(failed)] = 0.0
        upper[list(failed)] = 0.0
        return cls(np.asarray(vehicle.allocation_matrix, float), lower, upper, failed,
                   vehicle.mass * vehicle.gravity)


def hover_wrench(actuators: ActuatorSet, attitude: np.ndarray) -> np.ndarray:
    """Body wrench (6,) that holds the vehicle at rest at attitude R (body to world): [R^T m g e3; 0]."""
    R = np.ascontiguousarray(attitude, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise CapabilityError("attitude: expected a finite 3x3 rotation matrix")
    return equations.body_wrench_request(R, actuators.weight * WORLD_UP, np.zeros(3))


def attitude_from_roll_pitch(roll_deg: float, pitch_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (MAVLink's ATTITUDE convention) from angles [deg]."""
    return Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()


# --------------------------------------------------------------------------------------------
# The linear programs
# --------------------------------------------------------------------------------------------
def _solve(c, A_eq, b_eq, lower, upper, A_ub=None, b_ub=None) -> np.ndarray | None:
    """HiGHS's optimum x, or None if the LP is infeasible; any other failure raises."""
    res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                                 bounds=np.column_stack([lower, upper]), method="highs")
    if res.status == 2:
        return None
    if res.status != 0:
        raise CapabilityError(f"linear program failed: {res.message}")
    return res.x


def max_along_rays(actuators: ActuatorSet, base: np.ndarray, directions: np.ndarray,
                   groups: np.ndarray | None = None) -> np.ndarray | None:
    """Largest s >= 0 with base_k + s d_k = A u_k attainable (u_k within the bounds), for K rays.

    base (6,) or (K, 6), directions (K, 6). Each ray has its own s (K,), or the rays of one group
    (``groups`` (K,) of ids 0..G-1) share one s (G,): by convexity of the attainable set, a box
    around a wrench is attainable iff its corners are, so a shared s over the corners is the box's
    largest size. One block-diagonal LP for all rays; None if some base_k is not attainable at all.
    """
    A, n = actuators.allocation_matrix, actuators.motor_count
    directions = np.atleast_2d(np.asarray(directions, float))
    K = directions.shape[0]
    base = np.broadcast_to(np.asarray(base, float), (K, 6))
    groups = np.arange(K) if groups is None else np.asarray(groups, int)
    m = int(groups.max()) + 1
    blocks = scipy.sparse.kron(scipy.sparse.identity(K), scipy.sparse.csr_matrix(A))
    ray = scipy.sparse.csr_matrix((-directions.ravel(), (np.arange(6 * K), np.repeat(groups, 6))), shape=(6 * K, m))
    c = np.concatenate([np.zeros(n * K), -np.ones(m)])
    lower = np.concatenate([np.tile(actuators.lower, K), np.zeros(m)])
    upper = np.concatenate([np.tile(actuators.upper, K), np.full(m, np.inf)])
    x = _solve(c, scipy.sparse.hstack([blocks, ray]).tocsc(), base.ravel(), lower, upper)
    return None if x is None else np.maximum(x[n * K:], 0.0)   # HiGHS may return -0 or -1e-12 at s = 0


def box_margins(actuators: ActuatorSet, wrenches: np.ndarray, rows: slice) -> np.ndarray | None:
    """For each wrench (K, 6), the largest s such that the wrench plus any extra in the box
    |dw_i| <= s on ``rows`` (0:3 force [N], 3:6 torque [N m]; zero on the others) stays attainable.
    One LP over the 8 corners of every box; None if some wrench is not attainable."""
    wrenches = np.atleast_2d(np.asarray(wrenches, float))
    corners = np.zeros((len(BOX_CORNERS), 6))
    corners[:, rows] = BOX_CORNERS
    K = len(wrenches)
    return max_along_rays(actuators, np.repeat(wrenches, len(corners), axis=0), np.tile(corners, (K, 1)),
                          groups=np.repeat(np.arange(K), len(corners)))


def best_headroom(actuators: ActuatorSet, wrench: np.ndarray) -> tuple[float, np.ndarray] | None:
    """(t, u): the allocation u with A u = wrench that keeps every working motor farthest from its
    bounds, t = min_i min(u_i - lower_i, upper_i - u_i) [N] (negative: some bound is violated by -t
    at best). None if no u at all makes the wrench (it is outside the range of the working columns)."""
    A, n = actuators.allocation_matrix, actuators.motor_count
    w = np.asarray(wrench, float)
    if w.shape != (6,) or not np.all(np.isfinite(w)):
        raise CapabilityError("wrench: expected 6 finite numbers")
    working = np.flatnonzero(actuators.working)
    # rows: lower_i - u_i + t <= 0 and u_i - upper_i + t <= 0 for each working motor i
    select = np.zeros((len(working), n))
    select[np.arange(len(working)), working] = 1.0
    A_ub = np.block([[-select, np.ones((len(working), 1))], [select, np.ones((len(working), 1))]])
    b_ub = np.concatenate([-actuators.lower[working], actuators.upper[working]])
    lower = np.where(actuators.working, -np.inf, actuators.lower)
    upper = np.where(actuators.working, np.inf, actuators.upper)
    c = np.zeros(n + 1)
    c[-1] = -1.0
    x = _solve(c, np.hstack([A, np.zeros((6, 1))]), w, np.append(lower, -np.inf), np.append(upper, np.inf),
               A_ub=A_ub, b_ub=b_ub)
    return None if x is None else (float(x[-1]), x[:n])


def wrench_attainable(actuators: ActuatorSet, wrench: np.ndarray) -> bool:
    """Whether some thrusts within the bounds make exactly this body wrench (6,)."""
    best = best_headroom(actuators, wrench)
    return best is not None and best[0] >= -HEADROOM_TOL


# --------------------------------------------------------------------------------------------
# Hover at one attitude
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HoverCheck:
    """Hover at one attitude: attainable or not, and how far from the edge.

    thrust_ratio: the largest zero-torque force along the hover direction R^T e3 over the weight
        (>= 1: hover attainable; the thrust-to-weight ratio left in that direction).
    headroom: the best allocation's smallest distance of a working motor to a bound [N].
    force_margin: the largest s such that hover plus any extra body force in the box |df_i| <= s
        (zero extra torque) stays attainable [N]; torque_margin likewise for torque [N m].
    """

    roll_deg: float
    pitch_deg: float
    wrench: np.ndarray               # (6,) the hover wrench [N, N m]
    feasible: bool
    thrust_ratio: float
    headroom: float | None           # N (None: not even without bounds)
    thrust: np.ndarray | None        # (n,) the max-headroom allocation [N]
    force_margin: float | None       # N   (None: hover not attainable)
    torque_margin: float | None      # N m


def _box_margin(actuators: ActuatorSet, wrench: np.ndarray, rows: slice) -> float:
    s = box_margins(actuators, wrench, rows)
    return 0.0 if s is None else float(s[0])    # None: hover sits on the edge within HEADROOM_TOL


def check_hover(actuators: ActuatorSet, roll_deg: float = 0.0, pitch_deg: float = 0.0,
                yaw_deg: float = 0.0) -> HoverCheck:
    """Hover at the attitude of these angles [deg] (ZYX); yaw changes nothing (docs/capability.md)."""
    angles = (roll_deg, pitch_deg, yaw_deg)
    if not all(math.isfinite(a) for a in angles):
        raise CapabilityError(f"attitude: angles must be finite, got {angles}")
    wrench = hover_wrench(actuators, attitude_from_roll_pitch(*angles[:2], yaw_deg))
    ray = np.concatenate([wrench[:3] / actuators.weight, np.zeros(3)])
    thrust_ratio = float(max_along_rays(actuators, np.zeros(6), ray[None])[0]) / actuators.weight
    best = best_headroom(actuators, wrench)
    headroom, thrust = (None, None) if best is None else best
    feasible = headroom is not None and headroom >= -HEADROOM_TOL
    return HoverCheck(
        roll_deg=float(roll_deg), pitch_deg=float(pitch_deg), wrench=wrench, feasible=feasible,
        thrust_ratio=thrust_ratio, headroom=headroom, thrust=thrust,
        force_margin=_box_margin(actuators, wrench, slice(0, 3)) if feasible else None,
        torque_margin=_box_margin(actuators, wrench, slice(3, 6)) if feasible else None)


# --------------------------------------------------------------------------------------------
# Survey over attitudes
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttitudeGrid:
    """Roll/pitch nodes covering every direction of gravity in the body frame once.

    Hover depends on R only through the body-frame up direction R^T e3 = (-sin p, cos p sin r,
    cos p cos r) (no yaw), so roll in [-180, 180) and pitch in [-90, 90] cover SO(3) (pitch beyond
    +-90 repeats: (r, p) and (r + 180, 180 - p) give the same direction). Each node weighs the
    area of its cell on the unit sphere (pitch band of one step, split among the roll nodes; the
    poles are one node each), so weighted sums are fractions of all attitudes (the Haar measure).
    """

    step_deg: float
    roll_deg: np.ndarray       # (K,)
    pitch_deg: np.ndarray      # (K,)
    weight: np.ndarray         # (K,) sums to 1
    up_body: np.ndarray        # (K, 3) R^T e3 of each node
    tilt_deg: np.ndarray       # (K,) angle between body z and world z

    @classmethod
    def make(cls, step_deg: float = DEFAULT_ATTITUDE_STEP_DEG) -> "AttitudeGrid":
        in_range = math.isfinite(step_deg) and 1.0 <= step_deg <= 90.0
        if not in_range or abs(180.0 / step_deg - round(180.0 / step_deg)) > 1e-9:
            raise CapabilityError(f"attitude step must be in [1, 90] deg and divide 180, got {step_deg}")
        per_half_turn = round(180.0 / step_deg)
        rolls = -180.0 + step_deg * np.arange(2 * per_half_turn)
        roll_list, pitch_list, weight_list = [], [], []
        for pitch in -90.0 + step_deg * np.arange(per_half_turn + 1):
            low, high = max(pitch - step_deg / 2, -90.0), min(pitch + step_deg / 2, 90.0)
            band = (math.sin(math.radians(high)) - math.sin(math.radians(low))) / 2.0
            at_pole = abs(abs(pitch) - 90.0) < 1e-9
            nodes = np.zeros(1) if at_pole else rolls
            roll_list.append(nodes)
            pitch_list.append(np.full(len(nodes), pitch))
            weight_list.append(np.full(len(nodes), band / len(nodes)))
        roll, pitch, weight = (np.concatenate(x) for x in (roll_list, pitch_list, weight_list))
        up = np.array([equations.body_wrench_request(attitude_from_roll_pitch(r, p), WORLD_UP, np.zeros(3))[:3]
                       for r, p in zip(roll, pitch)])
        tilt = np.degrees(np.arccos(np.clip(up[:, 2], -1.0, 1.0)))
        return cls(float(step_deg), roll, pitch, weight, up, tilt)

    def __len__(self) -> int:
        return len(self.roll_deg)


@dataclass(frozen=True)
class AttitudeSurvey:
    """Hover over an attitude grid for one failure set."""

    grid: AttitudeGrid
    thrust_ratio: np.ndarray   # (K,) zero-torque thrust along R^T e3 / weight at each node
    feasible: np.ndarray       # (K,) bool, thrust_ratio >= 1
    fraction: float            # area-weighted: the fraction of all attitudes where hover is attainable
    node_fraction: float       # plain fraction of grid nodes
    min_tilt_deg: float | None  # smallest tilt of a feasible node (None: none)
    min_tilt_index: int | None  # that node
    best_index: int            # node of the largest thrust ratio
    force_margin: np.ndarray | None = None    # (K,) box margins of hover [N] (NaN: hover not attainable
    torque_margin: np.ndarray | None = None   # (K,) [N m]  there); None: not surveyed (margins=False)


def _max_margin_index(survey: AttitudeSurvey) -> int | None:
    """Node of the largest force margin (None: margins not surveyed or hover attainable nowhere)."""
    if survey.force_margin is None or not survey.feasible.any():
        return None
    return int(np.nanargmax(survey.force_margin))


def _survey_margins(actuators: ActuatorSet, grid: AttitudeGrid, ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Force and torque box margins of hover at the nodes where it is attainable (NaN elsewhere).
    Nodes within THRUST_RATIO_TOL of the edge get 0 without an LP: one slightly unattainable base
    wrench would make the whole block LP infeasible."""
    margins = np.full((2, len(grid)), np.nan)
    margins[:, ratio >= 1.0 - THRUST_RATIO_TOL] = 0.0
    inside = np.flatnonzero(ratio > 1.0 + THRUST_RATIO_TOL)
    if len(inside):
        wrenches = np.hstack([grid.up_body[inside] * actuators.weight, np.zeros((len(inside), 3))])
        for row, part in enumerate((slice(0, 3), slice(3, 6))):
            margins[row, inside] = box_margins(actuators, wrenches, part)
    return margins[0], margins[1]


def survey_attitudes(actuators: ActuatorSet, grid: AttitudeGrid, margins: bool = False) -> AttitudeSurvey:
    """Zero-torque thrust along the hover direction at every grid node (one block-diagonal LP) and,
    with ``margins``, hover's force and torque box margins at every node (two more)."""
    rays = np.hstack([grid.up_body, np.zeros((len(grid), 3))])
    ratio = max_along_rays(actuators, np.zeros(6), rays) / actuators.weight
    feasible = ratio >= 1.0 - THRUST_RATIO_TOL
    force_margin, torque_margin = _survey_margins(actuators, grid, ratio) if margins else (None, None)
    least_tilted = int(np.argmin(np.where(feasible, grid.tilt_deg, np.inf))) if feasible.any() else None
    return AttitudeSurvey(
        grid=grid, thrust_ratio=ratio, feasible=feasible, fraction=float(grid.weight[feasible].sum()),
        node_fraction=float(feasible.mean()),
        min_tilt_deg=None if least_tilted is None else float(grid.tilt_deg[least_tilted]), min_tilt_index=least_tilted,
        best_index=int(np.argmax(ratio)), force_margin=force_margin, torque_margin=torque_margin)


# --------------------------------------------------------------------------------------------
# Attainable wrench along each axis
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AxisReach:
    """Largest extra wrench along +-each body axis (Fx, Fy, Fz [N], Mx, My, Mz [N m]) from ``base``."""

    base: np.ndarray           # (6,)
    positive: np.ndarray       # (6,)
    negative: np.ndarray       # (6,) magnitudes, >= 0


def axis_reach(actuators: ActuatorSet, base: np.ndarray) -> AxisReach | None:
    """Reach along the 12 signed axes from ``base`` (one LP); None if ``base`` is not attainable."""
    axes = np.vstack([np.eye(6), -np.eye(6)])
    s = max_along_rays(actuators, base, axes)
    return None if s is None else AxisReach(np.asarray(base, float), s[:6], s[6:])


# --------------------------------------------------------------------------------------------
# Failure sets and the report
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FailureReport:
    """Everything the analysis says of one failure set."""

    actuators: ActuatorSet
    level: HoverCheck          # at R = I
    best: HoverCheck           # at the survey's node of the largest thrust ratio
    survey: AttitudeSurvey
    reach_hover: AxisReach | None   # around the level hover wrench (None: not attainable level)
    reach_zero: AxisReach           # from the zero wrench: the attainable set's size per axis
    verdict: Survivability

    @property
    def failed_motors(self) -> tuple[int, ...]:
        """1-based, as the command line and MAVLink number motors."""
        return tuple(i + 1 for i in self.actuators.failed)

    def to_json(self) -> dict:
        def check(h: HoverCheck) -> dict:
            return {"roll_deg": h.roll_deg, "pitch_deg": h.pitch_deg, "feasible": h.feasible,
                    "thrust_ratio": h.thrust_ratio, "headroom_n": h.headroom, "force_margin_n": h.force_margin,
                    "torque_margin_nm": h.torque_margin,
                    "thrust_n": None if h.thrust is None or not h.feasible else h.thrust.tolist()}

        def reach(r: AxisReach | None) -> dict | None:
            return None if r is None else {"axes": list(AXIS_NAMES), "positive": r.positive.tolist(),
                                           "negative": r.negative.tolist()}
        s = self.survey
        return {
            "failed_motors": list(self.failed_motors), "rank": self.actuators.rank,
            "nullspace_dim": self.actuators.nullspace_dim, "verdict": self.verdict.name,
            "level": check(self.level), "best": check(self.best),
            "survey": {"step_deg": s.grid.step_deg, "fraction": s.fraction, "node_fraction": s.node_fraction,
                       "min_tilt_deg": s.min_tilt_deg,
                       "min_tilt_roll_pitch_deg": None if s.min_tilt_index is None else
                       [s.grid.roll_deg[s.min_tilt_index], s.grid.pitch_deg[s.min_tilt_index]],
                       "roll_deg": s.grid.roll_deg.tolist(),
                       "pitch_deg": s.grid.pitch_deg.tolist(),
                       "thrust_ratio": np.round(s.thrust_ratio, 5).tolist(),
                       "force_margin_n": _json_array(s.force_margin), "torque_margin_nm": _json_array(s.torque_margin),
                       "max_force_margin_node": _max_margin_index(s)},
            "reach_hover": reach(self.reach_hover), "reach_zero": reach(self.reach_zero),
        }


def _json_array(values: np.ndarray | None) -> list | None:
    """NaN (not attainable there) as null, so the file is strict JSON."""
    return None if values is None else [None if math.isnan(v) else round(float(v), 5) for v in values]


def _verdict(level: HoverCheck, survey: AttitudeSurvey) -> Survivability:
    if survey.feasible.all() and level.feasible:
        return Survivability.EVERY_ATTITUDE
    if level.feasible:
        return Survivability.LEVEL
    return Survivability.TILTED_ONLY if survey.feasible.any() else Survivability.NOWHERE


def analyze(vehicle: VehicleParams, failed: tuple[int, ...] | list[int] = (), grid: AttitudeGrid | None = None,
            lower: np.ndarray | None = None, upper: np.ndarray | None = None, margins: bool = False) -> FailureReport:
    """The capability of ``vehicle`` with the 0-based motors ``failed`` (bounds: the vehicle's);
    ``margins`` also surveys hover's box margins at every attitude (about 3x the time)."""
    actuators = ActuatorSet.from_vehicle(vehicle, failed, lower, upper)
    grid = AttitudeGrid.make() if grid is None else grid
    survey = survey_attitudes(actuators, grid, margins)
    level = check_hover(actuators)
    i = survey.best_index
    best = check_hover(actuators, grid.roll_deg[i], grid.pitch_deg[i])
    return FailureReport(
        actuators=actuators, level=level, best=best, survey=survey,
        reach_hover=axis_reach(actuators, level.wrench) if level.feasible else None,
        reach_zero=axis_reach(actuators, np.zeros(6)), verdict=_verdict(level, survey))


def failure_sets(motor_count: int, max_failed: int = DEFAULT_MAX_FAILED) -> list[tuple[int, ...]]:
    """(), then every single failure, then every pair, ... up to ``max_failed`` (0-based)."""
    return [combo for k in range(max_failed + 1) for combo in itertools.combinations(range(motor_count), k)]


def analyze_all(vehicle: VehicleParams, grid: AttitudeGrid | None = None,
                max_failed: int = DEFAULT_MAX_FAILED, margins: bool = False) -> list[FailureReport]:
    """The healthy vehicle, every single failure and every pair (8 + 28 for the OmniOcta)."""
    grid = AttitudeGrid.make() if grid is None else grid
    return [analyze(vehicle, combo, grid, margins=margins) for combo in failure_sets(vehicle.rotor_count, max_failed)]


@dataclass(frozen=True)
class VehicleCapability:
    """The loader's capability analysis of one vehicle file: its failure cases over one grid."""

    vehicle: str                     # the vehicle's name
    source: str                      # the file it came from
    weight: float                    # m g [N]
    grid: AttitudeGrid
    cases: list[FailureReport]       # the healthy vehicle first

    def to_json(self) -> dict:
        return {"vehicle": self.vehicle, "source": self.source, "weight_n": self.weight,
                "attitude_step_deg": self.grid.step_deg, "attitudes": len(self.grid),
                "cases": [case.to_json() for case in self.cases]}


def vehicle_capability(path: str | Path = DEFAULT_VEHICLE, failed: list[int] | None = None,
                       step_deg: float = DEFAULT_ATTITUDE_STEP_DEG, margins: bool = False) -> VehicleCapability:
    """The loader's capability analysis: load a vehicle file and analyze it with the 1-based motors
    ``failed`` off (after the healthy vehicle), or with every single and pair failure when None."""
    vehicle = load_vehicle(path)
    grid = AttitudeGrid.make(step_deg)
    if failed is None:
        cases = analyze_all(vehicle, grid, margins=margins)
    else:
        if len(set(failed)) != len(failed):
            raise CapabilityError(f"a motor is listed twice in --fail {failed}")
        cases = [analyze(vehicle, failed_set, grid, margins=margins) for failed_set in ((), tuple(m - 1 for m in failed))]
    return VehicleCapability(vehicle.name, vehicle.source, vehicle.mass * vehicle.gravity, grid, cases)


# --------------------------------------------------------------------------------------------
# Text tables
# --------------------------------------------------------------------------------------------
def _num(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_survey_table(reports: list[FailureReport]) -> str:
    """One row per failure set: rank, hover level (ratio, margins), the survey and the verdict."""
    surveyed = bool(reports) and reports[0].survey.force_margin is not None
    header = (f"{'failed':<8}{'rank':>5}{'null':>5}{'level':>7}{'T/W lvl':>9}{'F marg':>8}{'M marg':>8}"
              f"{'attit.':>8}{'tilt':>6}{'T/W max':>9}{'at roll,pitch':>15}"
              + (f"{'F marg max':>11}{'M there':>8}{'at roll,pitch':>15}" if surveyed else "") + "  verdict")
    units = (f"{'motors':<8}{'':>5}{'dim':>5}{'hover':>7}{'[-]':>9}{'[N]':>8}{'[N m]':>8}"
             f"{'[%]':>8}{'[deg]':>6}{'[-]':>9}{'[deg]':>15}" + (f"{'[N]':>11}{'[N m]':>8}{'[deg]':>15}" if surveyed else ""))
    lines = [header, units]
    for r in reports:
        s, lvl = r.survey, r.level
        failed = ",".join(str(m) for m in r.failed_motors) or "none"
        i = s.best_index
        best_at = f"{s.grid.roll_deg[i]:.0f},{s.grid.pitch_deg[i]:.0f}" if s.feasible.any() else "-"
        lines.append(
            f"{failed:<8}{r.actuators.rank:>5}{r.actuators.nullspace_dim:>5}{'yes' if lvl.feasible else 'no':>7}"
            f"{lvl.thrust_ratio:>9.3f}{_num(lvl.force_margin):>8}{_num(lvl.torque_margin):>8}"
            f"{100 * s.fraction:>8.1f}{_num(s.min_tilt_deg, 0):>6}{s.thrust_ratio[s.best_index]:>9.3f}"
            f"{best_at:>15}{_margin_columns(s) if surveyed else ''}  {r.verdict.name}")
    return "\n".join(lines)


def _margin_columns(survey: AttitudeSurvey) -> str:
    k = _max_margin_index(survey)
    if k is None:
        return f"{'-':>11}{'-':>8}{'-':>15}"
    at = f"{survey.grid.roll_deg[k]:.0f},{survey.grid.pitch_deg[k]:.0f}"
    return f"{survey.force_margin[k]:>11.2f}{survey.torque_margin[k]:>8.2f}{at:>15}"


def format_reach_table(reports: list[FailureReport], around_hover: bool = True) -> str:
    """Reach along +-each axis per failure set, around level hover (or from zero)."""
    head = "".join(f"{sign + name:>8}" for name in AXIS_NAMES for sign in "+-")
    lines = [f"{'failed':<8}{head}   ([N] for F, [N m] for M)"]
    for r in reports:
        reach = r.reach_hover if around_hover else r.reach_zero
        failed = ",".join(str(m) for m in r.failed_motors) or "none"
        if reach is None:
            lines.append(f"{failed:<8}  (level hover not attainable)")
            continue
        cells = "".join(f"{reach.positive[k]:>8.2f}{reach.negative[k]:>8.2f}" for k in range(6))
        lines.append(f"{failed:<8}{cells}")
    return "\n".join(lines)

"""``python -m sitl replay FILE.ulg [--rrd OUT]``: a ULog flight log as a Rerun recording (docs/viz.md).

Reads our ULogs (flightstack/logging/logger.py writes them) and PX4's, which share the topics it draws:

==================================  ===========================================================
vehicle_local_position (x, y, z)    the vehicle's position (NED -> world ENU)
vehicle_attitude (q)                its attitude (body FRD -> world NED, as body FLU -> world ENU)
vehicle_local_position_setpoint     the reference position (and the position error, the
                                    setpoint interpolated at the position's times)
vehicle_attitude_setpoint (q_d)     the reference attitude
actuator_motors (control)           the motor commands, control x the vehicle's u_max [N]: a
                                    ULog has the commands (u_cmd), not the motors' thrust
control_allocator_status            allocation_source (ours; PX4's has none)
rhno_planner_status                 last_solve_ms (ours)
==================================  ===========================================================

The first two are needed; the others are drawn when present. The vehicle file (``--vehicle``)
gives the rotors' geometry and u_max. CiLQR's predicted trajectories are not in a ULog.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flightstack.vehicle.params import VehicleConfigError, VehicleParams, load_vehicle
from flightstack.model.frames import ENU_TO_NED, FLU_TO_FRD, quaternion_to_rotation

from sitl.viz import FlightTrack, Series, VehicleGeometry, VizUnavailable, write_recording


class ReplayError(ValueError):
    """A file this replay cannot draw; the message names the file and what is missing."""


def _topic(ulog, name: str):
    found = [d for d in ulog.data_list if d.name == name and d.multi_id == 0]
    return found[0].data if found else None


def _times(data) -> np.ndarray:
    return np.asarray(data["timestamp"], float) * 1e-6


def _columns(data, stem: str, count: int) -> np.ndarray:
    return np.stack([np.asarray(data[f"{stem}[{i}]"], float) for i in range(count)], axis=1)


def _enu(data) -> np.ndarray:
    ned = np.stack([np.asarray(data[k], float) for k in ("x", "y", "z")], axis=1)
    return ned @ ENU_TO_NED.T


def _attitudes(q: np.ndarray) -> np.ndarray:
    """(m, 4) w, x, y, z of body FRD -> world NED, as (m, 3, 3) body FLU -> world ENU."""
    R_ned_frd = np.array([quaternion_to_rotation(row) for row in q]).reshape(-1, 3, 3)
    return ENU_TO_NED @ R_ned_frd @ FLU_TO_FRD


def track_from_ulog(path: str | Path, vehicle: VehicleParams) -> FlightTrack:
    """The flight of a ULog file (ReplayError if it is not one, or lacks the pose topics)."""
    from pyulog import ULog
    path = Path(path)
    try:
        ulog = ULog(str(path))
    except Exception as exc:                        # noqa: BLE001: pyulog raises many kinds on a bad file
        raise ReplayError(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})") from None
    position, attitude = _topic(ulog, "vehicle_local_position"), _topic(ulog, "vehicle_attitude")
    missing = [name for name, d in (("vehicle_local_position", position), ("vehicle_attitude", attitude)) if d is None]
    if missing:
        raise ReplayError(f"{path}: no {' and no '.join(missing)} topic, so no pose to draw")
    track = FlightTrack(Series(_times(position), _enu(position)),
                        Series(_times(attitude), _attitudes(_columns(attitude, "q", 4))), name=path.stem)
    setpoint = _topic(ulog, "vehicle_local_position_setpoint")
    if setpoint is not None and len(setpoint["timestamp"]):
        track.ref_position = Series(_times(setpoint), _enu(setpoint))
        t = track.position.t
        ref = np.stack([np.interp(t, track.ref_position.t, track.ref_position.values[:, i]) for i in range(3)], axis=1)
        track.position_error = Series(t, np.linalg.norm(ref - track.position.values, axis=1))
    attitude_sp = _topic(ulog, "vehicle_attitude_setpoint")
    if attitude_sp is not None and len(attitude_sp["timestamp"]):
        track.ref_attitude = Series(_times(attitude_sp), _attitudes(_columns(attitude_sp, "q_d", 4)))
    motors = _topic(ulog, "actuator_motors")
    if motors is not None and len(motors["timestamp"]):
        n = vehicle.rotor_count
        control = np.nan_to_num(_columns(motors, "control", n))
        track.thrust = Series(_times(motors), control * np.asarray(vehicle.thrust_max, float))
    status = _topic(ulog, "control_allocator_status")
    if status is not None and "allocation_source" in status:
        track.allocation_source = Series(_times(status), np.asarray(status["allocation_source"], float))
    planner = _topic(ulog, "rhno_planner_status")
    if planner is not None and len(planner["timestamp"]):
        solved = np.asarray(planner["solves"]) > 0
        track.solve_time_ms = Series(_times(planner)[solved], np.asarray(planner["last_solve_ms"], float)[solved])
    return track


def replay(path: str | Path, out: str | Path | None = None, vehicle: VehicleParams | None = None) -> Path:
    """Write the ULog's recording (default: beside it, FILE.rrd) and return its path."""
    vehicle = vehicle or load_vehicle()
    path = Path(path)
    out = Path(out) if out is not None else path.with_suffix(".rrd")
    track = track_from_ulog(path, vehicle)
    return write_recording(track, VehicleGeometry.of(vehicle), out, thrust_label="u_cmd")


# -- command line (sitl/cli adds the subcommand) ---------------------------------------------------

def add_replay_parser(sub: argparse._SubParsersAction) -> None:
    rp = sub.add_parser("replay", help="convert a ULog flight log (ours or PX4's) into a Rerun recording "
                                       "(.rrd) with the 3D view (docs/viz.md)")
    rp.add_argument("ulog", metavar="FILE.ulg")
    rp.add_argument("--rrd", default=None, metavar="OUT", help="recording to write (default: FILE.rrd beside it)")
    rp.add_argument("--vehicle", default="omniocta", help="vehicle TOML file or built-in name (rotor geometry, u_max)")
    rp.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    from sitl.cli import CliError
    if not Path(args.ulog).is_file():
        raise CliError(f"no such file: {args.ulog}")
    try:
        out = replay(args.ulog, args.rrd, load_vehicle(args.vehicle))
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    except (ReplayError, VizUnavailable) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {args.rrd or 'the recording'}: {exc.strerror}") from None
    print(f"wrote {out} (open it: rerun {out}, or docs/viz.md)")
    return 0

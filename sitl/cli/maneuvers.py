"""``python -m sitl maneuvers``: design the recovery maneuvers of a vehicle and store them beside its
file (flightstack/health/maneuver.py; docs/failures.md, "Recovery maneuvers"). Needs the optional
extra: ``pip install '.[ocp]'`` (CasADi with IPOPT)."""

from __future__ import annotations

import argparse
import multiprocessing
from pathlib import Path

from sitl.cli.options import CliError, writable_parent


def add_parser(sub: argparse._SubParsersAction) -> None:
    man = sub.add_parser("maneuvers", help="design the recovery maneuvers (the turn after a motor failure in "
                                           "hover) and store them beside the vehicle file; needs '.[ocp]'")
    man.add_argument("--vehicle", default="omniocta", help="vehicle TOML file or built-in name")
    man.add_argument("--fail", type=int, action="append", default=None, metavar="MOTOR",
                     help="design for this failure set only, 1-based; repeat for a pair (default: every single "
                          "failure and pair where level hover is infeasible and some attitude hovers)")
    man.add_argument("--singles", action="store_true", help="single failures only")
    man.add_argument("--out", default=None, metavar="FILE",
                     help="where to write (default: <vehicle>.maneuvers.npz beside the vehicle file)")
    man.add_argument("--workers", type=int, default=max(1, multiprocessing.cpu_count()), metavar="N",
                     help="processes that solve in parallel (default: the CPU count)")
    man.set_defaults(func=cmd_maneuvers)


def needs_maneuver(vehicle, failed: tuple[int, ...], attitudes) -> bool:
    """Level hover infeasible, and some attitude hovers: the turn the recovery must make."""
    from flightstack.analysis.capability import ActuatorSet, check_hover
    if check_hover(ActuatorSet.from_vehicle(vehicle, failed)).feasible:
        return False
    return bool(attitudes.survey(failed).feasible.any())


#: the failure's time in the run that finds the detected variant's start [s] (the hover has settled)
DETECTION_RUN_FAIL_T = 1.0


def detected_start(vehicle, failed: tuple[int, ...]):
    """The state the residual detector finds a failure in hover in: the stack flown in lockstep (hover,
    MBNO, truth estimator) with the motors off at DETECTION_RUN_FAIL_T, read at the tick the failure is
    known, in the frame of the pose at the failure (None if the detector does not find it in 0.5 s)."""
    import numpy as np

    from flightstack.health.failures import DetectionMode, FailureSettings
    from flightstack.health.maneuver_design import StartState
    from flightstack.health.recovery import RecoverySettings
    from flightstack.model.frames import euler_zyx
    from flightstack.navigation.poses import level_attitude
    from sitl.failures import FailureEvent
    from sitl.runner import run_scenario
    result = run_scenario("hover", "mbno", vehicle=vehicle, duration=DETECTION_RUN_FAIL_T + 0.5,
                          fail_motor=[FailureEvent(m, DETECTION_RUN_FAIL_T) for m in failed],
                          failure=FailureSettings(mode=DetectionMode.RESIDUAL), recovery=RecoverySettings(enabled=False))
    known = result.metrics.get("failure_known_t_s")
    if known is None:
        return None
    log, k0 = result.log, int(round(DETECTION_RUN_FAIL_T / vehicle.dt))
    k = int(round(known / vehicle.dt))
    H = level_attitude(euler_zyx(log["attitude"][k0])[2])     # the heading at the failure
    thrust = np.array(log["u_act"][k - 1], float)       # the motors entering the tick
    thrust[list(failed)] = 0.0
    return StartState(H.T @ (log["position"][k] - log["position"][k0]), H.T @ log["velocity"][k],
                      H.T @ log["attitude"][k], np.array(log["angular_velocity"][k], float), thrust)


def _design_one(job: tuple[str, tuple[int, ...], str]):
    import numpy as np

    from flightstack.health.maneuver import level_hover_thrust
    from flightstack.health.maneuver_design import DesignError, design
    from flightstack.health.recovery import RecoveryAttitudes
    from flightstack.vehicle.params import load_vehicle
    path, failed, variant = job
    vehicle = load_vehicle(path)
    choice = RecoveryAttitudes(vehicle).choose(failed, np.eye(3))
    start = None
    if variant == "detected":
        start = detected_start(vehicle, failed)
        if start is None:
            return failed, variant, None, "the detector does not find it in hover", choice
    try:
        stored, seconds = design(vehicle, failed, level_hover_thrust(vehicle), choice.up_body, start)
    except DesignError as exc:
        return failed, variant, None, str(exc), choice
    return failed, variant, stored, seconds, choice


def cmd_maneuvers(args: argparse.Namespace) -> int:
    import numpy as np

    from flightstack.health.maneuver import (VARIANTS, ManeuverLibrary, level_hover_thrust, library_key, library_path,
                                             sample)
    from flightstack.analysis.capability import ActuatorSet, CapabilityError
    from flightstack.health.maneuver_design import DesignError, require_casadi
    from flightstack.health.recovery import RecoveryAttitudes, failure_sets
    from flightstack.vehicle.params import VehicleConfigError, load_vehicle
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    try:
        require_casadi()
    except DesignError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out) if args.out else library_path(vehicle)
    if out is None or not writable_parent(str(out)):
        raise CliError(f"--out must be a file in a writable directory, got {out}")
    if args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    n = vehicle.rotor_count
    if args.fail:
        sets = [tuple(sorted({m - 1 for m in args.fail}))]
        try:
            ActuatorSet.from_vehicle(vehicle, sets[0])          # names a motor the vehicle does not have
        except CapabilityError as exc:
            raise CliError(f"--fail: {exc}") from None
    else:
        attitudes = RecoveryAttitudes(vehicle)
        sets = [s for s in failure_sets(n, pairs=not args.singles) if needs_maneuver(vehicle, s, attitudes)]
    print(f"designing the recovery maneuvers of {len(sets)} failure sets (and the detected variant of the "
          f"single ones) for {vehicle.source} on {args.workers} processes (about 30 s each)")
    hover = level_hover_thrust(vehicle)
    library = ManeuverLibrary(library_key(vehicle, hover), hover, {}, vehicle)
    if out.exists():                                   # keep the sets not designed again, if still valid
        old, _ = ManeuverLibrary.for_vehicle(vehicle, out)
        if old is not None:
            library.stored.update({key: entry for key, entry in old.stored.items() if key[1] in VARIANTS})
    # the detected variant for single failures (the detector finds one motor at a time)
    jobs = [(str(vehicle.source), s, "known") for s in sets] + \
           [(str(vehicle.source), s, "detected") for s in sets if len(s) == 1]
    context = multiprocessing.get_context("spawn")
    with context.Pool(args.workers) as pool:
        for failed, variant, stored, detail, choice in pool.imap_unordered(_design_one, jobs):
            motors = "+".join(str(i + 1) for i in failed) + ("" if variant == "known" else f" ({variant})")
            if stored is None:
                print(f"  motors {motors}: {detail}")
                continue
            library.stored[(failed, variant)] = stored
            maneuver = sample(vehicle, stored.turn)
            tilt = np.degrees(np.arccos(np.clip(maneuver.final_attitude[2, 2], -1.0, 1.0)))
            print(f"  motor {motors}: least excursion {maneuver.excursion * 100:5.1f} cm, to r{choice.roll_deg:.0f} "
                  f"p{choice.pitch_deg:.0f} (tilt {tilt:.0f} deg), largest body rate "
                  f"{np.abs(maneuver.angular_velocity).max():.1f} rad/s, solved in {detail:.0f} s")
    library.save(out)
    print(f"wrote {len(library)} maneuvers ({len(library.failure_sets())} known, "
          f"{len(library.failure_sets('detected'))} detected) to {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0

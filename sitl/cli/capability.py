"""``python -m sitl capability``: which wrenches and hover attitudes remain attainable with failed
motors (docs/capability.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightstack.vehicle.params import VehicleConfigError

from sitl.cli.options import CliError, writable_parent


def add_parser(sub: argparse._SubParsersAction) -> None:
    from flightstack.analysis.capability import DEFAULT_ATTITUDE_STEP_DEG
    cap = sub.add_parser("capability", help="which wrenches and hover attitudes remain attainable with failed "
                                             "motors (every single and pair failure by default)")
    cap.add_argument("--vehicle", default="omniocta", help="vehicle TOML file or built-in name")
    cap.add_argument("--fail", type=int, action="append", default=None, metavar="MOTOR",
                     help="failed motor, 1-based; repeat for several (default: the healthy vehicle, every "
                          "single failure and every pair)")
    cap.add_argument("--attitude-step", type=float, default=DEFAULT_ATTITUDE_STEP_DEG, metavar="DEG",
                     help="roll/pitch spacing of the attitude survey, dividing 180 "
                          f"(default {DEFAULT_ATTITUDE_STEP_DEG:g})")
    cap.add_argument("--margins", action="store_true",
                     help="also survey hover's force and torque margins at every attitude (about 3x the time)")
    cap.add_argument("--json", default=None, metavar="FILE", help="also write every number (and the survey maps) here")
    cap.set_defaults(func=cmd_capability)


def cmd_capability(args: argparse.Namespace) -> int:
    import json

    from flightstack.analysis.capability import (CapabilityError, format_reach_table, format_survey_table,
                                                 vehicle_capability)
    if args.json is not None and not writable_parent(args.json):
        raise CliError(f"--json must be a file in a writable directory, got {args.json!r}")
    try:
        capability = vehicle_capability(args.vehicle, args.fail, args.attitude_step, args.margins)
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    except CapabilityError as exc:
        raise CliError(str(exc)) from None
    cases = capability.cases
    print(f"capability of {capability.vehicle} ({capability.source}): hover (weight {capability.weight:.3f} N) at "
          f"{len(capability.grid)} attitudes, roll/pitch step {capability.grid.step_deg:g} deg (yaw does not matter)")
    print(format_survey_table(cases))
    shown = [case for case in cases if len(case.actuators.failed) <= 1] if args.fail is None else cases
    print("\nextra wrench along each body axis around level hover:")
    print(format_reach_table(shown))
    print("\nattainable wrench along each body axis from zero (the attainable set's size):")
    print(format_reach_table(shown, around_hover=False))
    if args.json is not None:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(capability.to_json(), indent=1))
        print(f"wrote {out}")
    return 0

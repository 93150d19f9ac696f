"""Command line: ``python -m sitl run --scenario paper --allocator mbno --out DIR``."""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
from pathlib import Path
from typing import Callable

from flightstack.planning import rhno
from flightstack.health.failures import DetectionMode, FailureSettings
from flightstack.control.gyro_filter import GyroFilterSettings
from flightstack.estimation.thrust_gain import ThrustGainMode, ThrustGainSettings
from flightstack.planning.planner import LATENCY_MODES, WARM_STARTS, PlannerSettings
from flightstack.health.recovery import RecoverySettings
from flightstack.vehicle.params import VehicleConfigError, load_vehicle

from sitl.mismatch import FIELDS as MISMATCH_FIELDS
from sitl.mismatch import MismatchError, load_mismatch, realize
from sitl.flight_log import DEFAULT_LOG_DIR, PROFILE_NAMES, LogDirError, check_log_dir
from sitl.runner import ALLOCATORS, run_scenario, thrust_gain_settings, write_outputs
from sitl.failures import parse_failure_spec
from sitl.progress import ProgressLine
from sitl.scenarios import SCENARIOS, ScenarioFileError, is_scenario_file, load_scenario_file

#: --low-latency-idle's help (run and serve).
LOW_LATENCY_IDLE_HELP = ("keep idle CPUs polling instead of halting while the loop runs (Linux PM QoS, "
                         "/dev/cpu_dma_latency = 0; root): faster, steadier ticks, at the cost of idle CPUs "
                         "burning their time, machine-wide")


class CliError(Exception):
    """Ends the program with a one-line message and exit code 2."""


def _check_out_dir(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create output directory {out}: {exc.strerror}") from None
    if not os.access(out, os.W_OK):
        raise CliError(f"output directory {out} is not writable")
    return out


def format_metrics(metrics: dict) -> str:
    rows = [
        ("position error mean [m]", metrics["pos_err_mean_m"]),
        ("position error RMS [m]", metrics["pos_err_rms_m"]),
        ("orientation error geodesic mean [rad]", metrics["ori_err_geodesic_mean_rad"]),
        ("orientation error geodesic RMS [rad]", metrics["ori_err_geodesic_rms_rad"]),
        ("orientation error Euler mean [rad]", metrics["ori_err_euler_mean_rad"]),
        ("orientation error Euler RMS [rad]", metrics["ori_err_euler_rms_rad"]),
        ("orientation error Euler pre-wrap mean [rad]", metrics["ori_err_euler_prewrap_mean_rad"]),
        ("orientation error Euler pre-wrap RMS [rad]", metrics["ori_err_euler_prewrap_rms_rad"]),
        ("u_act total variation [N]", metrics["u_act_tv_total"]),
        ("u_act total variation 30-37 s [N]", metrics["u_act_tv_30_37s_total"]),
        ("ticks with a motor at zero", metrics["ticks_with_motor_at_zero"]),
        ("ticks", metrics["ticks"]),
        ("wall time [s]", metrics["wall_time_s"]),
        ("real-time factor", metrics["real_time_factor"]),
        ("tick compute p50 [ms]", metrics.get("tick_compute_ms_p50", float("nan"))),
        ("tick compute p99 [ms]", metrics.get("tick_compute_ms_p99", float("nan"))),
    ]
    for key in sorted(k for k in metrics if k.startswith("planner_")):
        rows.append((key.replace("planner_", "planner ").replace("_", " "), metrics[key]))
    width = max(len(name) for name, _ in rows)
    lines = []
    for name, value in rows:
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        lines.append(f"  {name:<{width}}  {text}")
    return "\n".join(lines)


# --- realism options (issue 14): estimator, sensors, wind ---------------------------------------
def _add_realism_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("sensors, estimator and wind")
    group.add_argument("--estimator", default=None,
                       help="truth (ground truth, the paper's; the default) or ekf (IMU + aids through the "
                            "error-state EKF)")
    group.add_argument("--sensors", default=None,
                       help="with --estimator ekf: mocap, gnss or a sensor TOML file (default mocap)")
    group.add_argument("--wind", default=None,
                       help="none, light, moderate, gust or a wind TOML file (default: the scenario's, else none)")


def _realism_options(args: argparse.Namespace) -> dict:
    """The estimator, sensor spec and wind spec of the command line, checked (CliError if not)."""
    from sitl.runner import ESTIMATORS
    from sitl.sensors import SensorConfigError, load_sensor_spec
    from sitl.wind import load_wind_spec

    if args.estimator is None:
        args.estimator = "truth"
    if args.estimator not in ESTIMATORS:
        raise CliError(f"unknown estimator {args.estimator!r}; choose from {', '.join(ESTIMATORS)}")
    if args.sensors is not None and args.estimator != "ekf":
        raise CliError("--sensors needs --estimator ekf (the truth estimator reads no sensors)")
    try:
        sensors = load_sensor_spec(args.sensors or "mocap") if args.estimator == "ekf" else None
        wind = None if args.wind is None else load_wind_spec(args.wind)
    except SensorConfigError as exc:
        raise CliError(str(exc)) from None
    return {"estimator": args.estimator, "sensors": sensors, "wind": wind}


def _cmd_run(args: argparse.Namespace) -> int:
    scenario = _scenario_of(args)
    if args.allocator not in ALLOCATORS:
        raise CliError(f"unknown allocator {args.allocator!r}; choose from {', '.join(ALLOCATORS)}")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration must be > 0, got {args.duration}")
    if args.substeps < 1:
        raise CliError(f"--substeps must be >= 1, got {args.substeps}")
    realism = _realism_options(args)
    out = _check_out_dir(args.out) if args.out else None
    if args.viz:
        _check_viz(out)
    if out is not None:
        try:
            check_log_dir(out)                   # log.ulg goes there: a probe write, as root passes os.access
        except LogDirError as exc:
            raise CliError(str(exc)) from None
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    failures = _failure_options(args, vehicle)
    # --- model mismatch: the plant flies a perturbed truth vehicle (sitl.mismatch) ---
    mismatch = None
    if args.mismatch is not None:
        try:
            mismatch = realize(load_mismatch(args.mismatch), vehicle, args.seed)
        except MismatchError as exc:
            raise CliError(str(exc)) from None
    try:
        planner = PlannerSettings(
            latency=args.latency, warm_start=args.warm_start, max_iterations=args.max_iterations,
            threads=args.planner_threads, time_budget=args.time_budget, seed=args.seed,
            keep_predictions=args.viz,
            model=rhno.ModelOptions(smoothing=args.smoothing, wrench_weight=args.wrench_weight,
                                   thrust_margin=args.thrust_margin))
        if args.realtime and args.latency == "zero":
            raise ValueError("--latency zero needs lockstep (drop --realtime)")
        if args.low_latency_idle and not args.realtime:
            raise ValueError("--low-latency-idle is for real time (add --realtime)")
        if planner.max_iterations < 1 or (planner.threads is not None and planner.threads < 1):
            raise ValueError("--max-iterations and --planner-threads must be >= 1")
    except ValueError as exc:
        raise CliError(str(exc)) from None
    result = run_scenario(scenario, args.allocator, vehicle=vehicle, duration=args.duration,
                          realtime=args.realtime, substeps=args.substeps, seed=args.seed,
                          low_latency_idle=args.low_latency_idle,
                          progress=not args.quiet, planner=planner, mismatch=mismatch,
                          ulog_path=None if out is None else out / "log.ulg",
                          log_profile=PROFILE_NAMES[args.log_profile], thrust_gain=_thrust_gain_options(args),
                          gyro_filter=_gyro_filter_options(args), **realism, **failures)
    print(f"scenario {args.scenario}, allocator {args.allocator}, vehicle {vehicle.name}")
    print(format_metrics(result.metrics))
    if out is not None:
        write_outputs(result, out)
        print(f"wrote {out / 'log.npz'}, {out / 'log.ulg'} and {out / 'metrics.json'}")
        if args.viz:
            _write_run_recording(result, vehicle, out / "recording.rrd", args.scenario)
        if result.flight_log is not None and result.flight_log.error:
            print(f"warning: {out / 'log.ulg'} is incomplete: {result.flight_log.error}", file=sys.stderr)
    return 0


def _check_viz(out: Path | None) -> None:
    """--viz before the run: a directory to write into, and Rerun installed."""
    from sitl.viz import VizUnavailable, import_rerun
    if out is None:
        raise CliError("--viz writes DIR/recording.rrd: give --out DIR")
    try:
        import_rerun()
    except VizUnavailable as exc:
        raise CliError(str(exc)) from None


def _write_run_recording(result, vehicle, path: Path, name: str) -> None:
    """--viz: the run's 3D view as a Rerun recording (sitl/viz.py), made from its log after the run."""
    from sitl.viz import VehicleGeometry, VizUnavailable, track_from_run, write_recording
    planner = result.flight_stack.reference_source
    try:
        track = track_from_run(result.log, getattr(planner, "predictions", None), vehicle.dt, name=name)
        write_recording(track, VehicleGeometry.of(vehicle), path)
    except VizUnavailable as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {path} (open it: rerun {path}, or docs/viz.md)")


# --- motor thrust gains (issue 21) ------------------------------------------------------------
#: --thrust-gain's values -> THR_EST_EN's modes
THRUST_GAIN_MODES = {m.name.lower().replace("_", "-"): m for m in ThrustGainMode}


def _add_thrust_gain_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("motor thrust gains (docs/thrust_estimation.md)")
    group.add_argument("--thrust-gain", default=None, choices=tuple(THRUST_GAIN_MODES),
                       help="allocate: learn each motor's thrust gain in flight and allocate with it (the default "
                            "with the truth estimator); log-only: learn and log it (the default with --estimator "
                            "ekf, where allocating with it was measured to hurt: docs/thrust_estimation.md); "
                            "off (THR_EST_EN)")
    group.add_argument("--thrust-gain-half-life", type=float, default=ThrustGainSettings.half_life, metavar="S",
                       help="half-life of the estimator's forgetting [s] (THR_EST_HALF)")


def _thrust_gain_options(args: argparse.Namespace) -> ThrustGainSettings:
    """--thrust-gain, or the run's default (sitl.runner.thrust_gain_settings: log-only with the EKF)."""
    default = thrust_gain_settings(getattr(args, "estimator", None) or "truth", None)
    if args.thrust_gain is None and default.mode == ThrustGainMode.LOG_ONLY:
        print("note: --estimator ekf: motor thrust gains learned and logged, not allocated with "
              "(--thrust-gain allocate to use them; docs/thrust_estimation.md)", file=sys.stderr)
    mode = default.mode if args.thrust_gain is None else THRUST_GAIN_MODES[args.thrust_gain]
    try:
        return ThrustGainSettings(mode=mode, half_life=args.thrust_gain_half_life)
    except ValueError as exc:
        raise CliError(str(exc)) from None


# --- the gyro low-pass (issue 24) ---------------------------------------------------------------
def _add_gyro_filter_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("gyro low-pass (docs/rate_filter.md)")
    group.add_argument("--gyro-cutoff", type=float, default=GyroFilterSettings.cutoff_hz, metavar="HZ",
                       help="cutoff of the 2nd-order Butterworth low-pass on the controllers' angular velocity "
                            "[Hz]; 0 disables it (IMU_GYRO_CUTOFF)")


def _gyro_filter_options(args: argparse.Namespace) -> GyroFilterSettings:
    try:
        return GyroFilterSettings(cutoff_hz=args.gyro_cutoff)
    except ValueError as exc:
        raise CliError(str(exc)) from None


# --- motor failures (issue 14): --fail-motor, detection, scenario files ------------------------
#: --failure-detection's values (and a scenario file's failure_detection) -> FD_MOTOR_EN's modes.
FAILURE_DETECTION = {m.name.lower(): m for m in DetectionMode}


def _add_failure_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("motor failures (docs/failures.md)")
    group.add_argument("--fail-motor", action="append", default=None, metavar="I@T",
                       help="motor I (1-based) stops at T seconds; repeat for more motors")
    group.add_argument("--failure-detection", default=None, choices=tuple(FAILURE_DETECTION),
                       help="known: the injection tells the flight stack (default); residual: it detects the "
                            "failure from the motor observer's residual (FD_MOTOR_EN)")
    group.add_argument("--detection-delay", type=int, default=None, metavar="TICKS",
                       help="known failures: ticks until the flight stack knows (FD_KNOWN_DELAY, default 0)")
    group.add_argument("--recovery", default=None, choices=("on", "off"),
                       help="on a failure fly at an attitude where hover is feasible (FD_REC_EN, default on) "
                            "or keep the setpoint's attitude (off)")


def _scenario_of(args: argparse.Namespace):
    """The run's scenario: a built-in name, or a scenario file whose options fill the ones the
    command line left unset (the command line's override the file's)."""
    if not is_scenario_file(args.scenario):
        if args.scenario not in SCENARIOS:
            raise CliError(f"unknown scenario {args.scenario!r}; choose from {', '.join(sorted(SCENARIOS))} "
                           "or a scenario .toml file")
        return args.scenario
    try:
        found = load_scenario_file(args.scenario)
    except ScenarioFileError as exc:
        raise CliError(str(exc)) from None
    for key in ("estimator", "sensors", "wind", "failure_detection", "detection_delay"):
        if getattr(args, key) is None:
            setattr(args, key, getattr(found, key))
    if args.fail_motor is None and found.fail_motor:
        args.fail_motor = list(found.fail_motor)
    if args.failure_detection is not None and args.failure_detection not in FAILURE_DETECTION:
        raise CliError(f"{args.scenario}: failure_detection must be one of {', '.join(FAILURE_DETECTION)}, "
                       f"got {args.failure_detection!r}")
    return found.scenario



def _failure_options(args: argparse.Namespace, vehicle) -> dict:
    """The failure schedule and the monitor's settings of the command line (CliError if bad)."""
    events = []
    for text in args.fail_motor or ():
        try:
            events.append(parse_failure_spec(text, vehicle.rotor_count))
        except ValueError as exc:
            raise CliError(f"--fail-motor: {exc}") from None
    settings = FailureSettings()
    if args.failure_detection is not None:
        settings.mode = FAILURE_DETECTION[args.failure_detection]
    if args.detection_delay is not None:
        settings.known_delay_ticks = args.detection_delay
    recovery = RecoverySettings()
    if getattr(args, "recovery", None) is not None:
        recovery.enabled = args.recovery == "on"
    return {"fail_motor": tuple(events), "failure": settings, "recovery": recovery}


def _valid_failure_specs(specs: list) -> bool:
    """Every I@T well formed (motor >= 1, time finite >= 0); the rotor count is checked with the vehicle."""
    try:
        for text in specs:
            parse_failure_spec(text, 1 << 31)
    except ValueError:
        return False
    return True


def _cmd_serve(args: argparse.Namespace) -> int:
    import signal

    from sitl.serve import ALLOCATOR_NAMES, ServeConfig, SitlServer

    if args.allocator not in ALLOCATOR_NAMES:
        raise CliError(f"unknown allocator {args.allocator!r}; choose from {', '.join(ALLOCATOR_NAMES)}")
    if not args.speed > 0:
        raise CliError(f"--speed must be > 0, got {args.speed}")
    realism = _realism_options(args)
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    failures = _failure_options(args, vehicle)
    if args.log_dir:
        try:
            check_log_dir(args.log_dir)         # at start, before the slow warm-up
        except LogDirError as exc:
            raise CliError(str(exc)) from None
    tlog = args.tlog
    if tlog is None:
        stamp = __import__("time").strftime("%Y%m%d-%H%M%S")
        tlog = str(Path("runs") / "tlogs" / f"sitl-{stamp}.tlog")
    config = ServeConfig(allocator=args.allocator, speed=args.speed, host=args.host, bind_host=args.bind,
                         gcs_port=args.gcs_port, gcs_local_port=args.gcs_local_port, api_port=args.api_port,
                         api_local_port=args.api_local_port, sysid=args.sysid, compid=args.compid, tlog=tlog,
                         lockstep=args.lockstep, bridge=args.bridge, low_latency_idle=args.low_latency_idle,
                         signing_key=args.signing_key,
                         signed_only=args.signed_only, log_dir=args.log_dir or None, log_profile=args.log_profile,
                         **realism, **failures)
    print("starting the SITL: on MAVLink at once, ready to arm when its kernels are loaded (a first run "
          "compiles them, about a minute; docs/startup.md)", flush=True)
    from mavlink_bridge.signing import SigningKeyError
    try:
        server = SitlServer(vehicle, config)
    except (SigningKeyError, LogDirError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot open {exc.filename or 'the MAVLink ports'}: {exc.strerror}") from None
    if args.load_params:
        try:
            errors = server.params.load_qgc(args.load_params)
        except (OSError, UnicodeDecodeError) as exc:
            errors = [f"cannot read it: {exc}"]
        if errors:                           # a config file with a bad entry is not half-applied silently
            server.stop()
            raise CliError(f"--load-params {args.load_params}: {len(errors)} bad entries, first: {errors[0]}")
    stop = __import__("threading").Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    server.start(background=True)
    print(f"SITL {vehicle.name} ({args.allocator}) serving MAVLink: ground station udp:{args.host}:{args.gcs_port} "
          f"(from :{args.gcs_local_port}), API udp:{args.host}:{args.api_port} (from :{args.api_local_port}), "
          f"sysid {args.sysid}; signing {_signing_mode(args)}; tlog {tlog}; flight logs {args.log_dir or 'off'}. "
          "Ctrl-C stops.", flush=True)
    view = _start_live_view(server, args) if args.viz else None
    t0 = __import__("time").monotonic()
    console = ProgressLine(enabled=not args.quiet)
    while not stop.wait(1.0):
        if args.duration is not None and server.tick * vehicle.dt >= args.duration:
            break
        for news in server.boot.drain_news():
            console.message(news)
        console.update(server.console_status())
    console.finish()
    if view is not None:
        view.stop()
    server.stop()
    if args.save_params:
        server.params.save_qgc(args.save_params, args.sysid, args.compid)
    wall = __import__("time").monotonic() - t0
    print(f"stopped after {server.tick} ticks ({wall:.1f} s wall), tick overruns {server.clock.overruns}, "
          f"bridge {dict(server.bridge.counters)}; tlog {tlog}")
    return 0


def _start_live_view(server, args: argparse.Namespace):
    """--viz: the live 3D view (sitl/viz.py) in a thread of its own, reading the bridge's snapshots."""
    from sitl.viz import LiveView, VizUnavailable
    try:
        view = LiveView(server.vehicle, server.telemetry, lambda: getattr(server._planner(), "prediction", None),
                        host=args.bind, grpc_port=args.viz_grpc_port, web_port=args.viz_web_port, save_to=args.viz_rrd)
        endpoints = view.start()
    except VizUnavailable as exc:
        server.stop()
        raise CliError(str(exc)) from None
    print(f"3D view: open {endpoints.web_url} in a browser (or: rerun {endpoints.grpc_url})", flush=True)
    return view


# --- security: option validation, signing keys -------------------------------------------------
#: A check of one option: (dest, predicate over a non-None value, what the value must be).
OptionCheck = tuple[str, Callable[[object], bool], str]
MAX_PORT = 65535
MAX_MAVLINK_ID = 255


def _finite_at_least(low: float, strict: bool = False):
    return lambda v: math.isfinite(v) and (v > low if strict else v >= low)


def _in_range(low: int, high: int):
    return lambda v: low <= v <= high


def _is_address(text: str) -> bool:
    try:
        socket.getaddrinfo(text, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError):
        return False
    return True


def _writable_parent(path: str) -> bool:
    """A file we can create: not a directory, under a writable directory (missing ones are made)."""
    parent = Path(path).absolute().parent
    while not parent.exists():
        parent = parent.parent
    return parent.is_dir() and os.access(parent, os.W_OK) and not Path(path).is_dir()


_PORT = (_in_range(1, MAX_PORT), f"a UDP port in 1..{MAX_PORT}")
_ID = (_in_range(1, MAX_MAVLINK_ID), f"a MAVLink id in 1..{MAX_MAVLINK_ID}")
_POSITIVE = (_finite_at_least(0.0, strict=True), "finite and > 0")
_NON_NEGATIVE = (_finite_at_least(0.0), "finite and >= 0")
_AT_LEAST_ONE = (_in_range(1, 1 << 31), ">= 1")
_FAILURE_CHECKS: list[OptionCheck] = [
    ("fail_motor", _valid_failure_specs, "I@T each: motor I 1-based, T seconds finite and >= 0, e.g. 3@20"),
    ("detection_delay", _in_range(0, 1 << 31), "an integer >= 0 ticks"),
]
#: Every option that can hold a bad value, per subcommand (choices are argparse's own check).
OPTION_CHECKS: dict[str, list[OptionCheck]] = {
    "run": [
        ("duration", *_POSITIVE), ("substeps", *_AT_LEAST_ONE), ("seed", _in_range(0, 2**32 - 1), "in 0..2^32-1"),
        ("max_iterations", *_AT_LEAST_ONE), ("wrench_weight", *_NON_NEGATIVE), ("smoothing", *_NON_NEGATIVE),
        ("thrust_margin", *_NON_NEGATIVE), ("planner_threads", *_AT_LEAST_ONE), ("time_budget", *_POSITIVE),
        *_FAILURE_CHECKS,
    ],
    "serve": [
        ("speed", *_POSITIVE), ("duration", *_POSITIVE),
        ("gcs_port", *_PORT), ("gcs_local_port", *_PORT), ("api_port", *_PORT), ("api_local_port", *_PORT),
        ("sysid", *_ID), ("compid", *_ID),
        ("host", _is_address, "an IPv4 address or host name"), ("bind", _is_address, "an IPv4 address or host name"),
        ("load_params", lambda p: Path(p).is_file(), "an existing QGroundControl .params file"),
        ("save_params", _writable_parent, "a file in a writable directory"),
        ("tlog", _writable_parent, "a file in a writable directory"),
        ("viz_grpc_port", *_PORT), ("viz_web_port", *_PORT),
        ("viz_rrd", _writable_parent, "a file in a writable directory"),
        *_FAILURE_CHECKS,
    ],
}


def validate_options(args: argparse.Namespace) -> None:
    """CliError naming the first option with a bad value (and what it must be)."""
    for dest, ok, requirement in OPTION_CHECKS.get(args.command, ()):
        value = getattr(args, dest, None)
        if value is not None and not ok(value):
            raise CliError(f"--{dest.replace('_', '-')} must be {requirement}, got {value!r}")
    if args.command == "serve":
        if args.gcs_local_port == args.api_local_port:
            raise CliError(f"--gcs-local-port and --api-local-port must differ, both are {args.gcs_local_port}")
        if args.signed_only and args.signing_key is None:
            raise CliError("--signed-only needs --signing-key FILE")
        if args.signing_key is not None:
            _load_signing_key(args.signing_key)


def _load_signing_key(path: str) -> None:
    from mavlink_bridge.signing import SigningKeyError, load_key_file
    try:
        load_key_file(path)
    except SigningKeyError as exc:
        raise CliError(str(exc)) from None


def _signing_mode(args: argparse.Namespace) -> str:
    return "required" if args.signed_only else ("on" if args.signing_key else "off")


def _cmd_keygen(args: argparse.Namespace) -> int:
    from mavlink_bridge.signing import SigningKeyError, generate_key_file
    try:
        generate_key_file(args.file, args.passphrase, overwrite=args.force)
    except SigningKeyError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote a 32-byte MAVLink signing key to {args.file} (mode 0600); "
          f"serve with: python -m sitl serve --signing-key {args.file} [--signed-only]")
    return 0


def _add_security_options(sub, serve: argparse.ArgumentParser) -> None:
    signing = serve.add_argument_group("MAVLink 2 signing (docs/security.md)")
    signing.add_argument("--signing-key", default=None, metavar="FILE",
                         help="sign outgoing packets and check incoming signatures with this key file "
                              "(python -m sitl keygen FILE)")
    signing.add_argument("--signed-only", action="store_true",
                         help="reject unsigned packets (but HEARTBEAT and radio status): commands, setpoints, "
                              "parameter and mission traffic must be signed")
    keygen = sub.add_parser("keygen", help="make a MAVLink 2 signing key file (32 bytes, mode 0600)")
    keygen.add_argument("file")
    keygen.add_argument("--passphrase", default=None,
                        help="derive the key as MAVProxy's 'signing setup PASSPHRASE' does (SHA-256) "
                             "instead of drawing it at random")
    keygen.add_argument("--force", action="store_true", help="replace an existing file")
    keygen.set_defaults(func=_cmd_keygen)


class OneLineParser(argparse.ArgumentParser):
    """argparse's errors as one line (not usage + error), exit code 2 as before."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def make_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m sitl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario in lockstep and write its log and metrics")
    run.add_argument("--scenario", default="paper",
                     help=f"one of: {', '.join(sorted(SCENARIOS))}, or a scenario .toml file (docs/failures.md)")
    run.add_argument("--allocator", default="mbno", help=f"one of: {', '.join(ALLOCATORS)}")
    run.add_argument("--out", default=None, help="directory for log.npz and metrics.json")
    run.add_argument("--vehicle", default="omniocta", help="vehicle TOML file or built-in name")
    run.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: scenario's)")
    run.add_argument("--substeps", type=int, default=1, help="rigid-body sub-steps per 2 ms tick")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--realtime", action="store_true", help="pace ticks by the wall clock")
    run.add_argument("--low-latency-idle", action="store_true", help=LOW_LATENCY_IDLE_HELP)
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--viz", action="store_true",
                     help="also write DIR/recording.rrd, the flight's 3D view (Rerun; the viz extra, docs/viz.md)")
    run.add_argument("--mismatch", default=None, metavar="FILE|SPEC",
                     help="fly a perturbed truth vehicle in the plant (the stack keeps the nominal one): a TOML "
                          "file or an inline table body, e.g. 'mass = 0.1, thrust_gain = {uniform = [-0.05, 0.05]}'; "
                          "--seed draws it. Fields: " + ", ".join(MISMATCH_FIELDS))
    cilqr = run.add_argument_group("CiLQR planner (--allocator cilqr)")
    cilqr.add_argument("--latency", default="handoff", choices=LATENCY_MODES,
                       help="handoff: plans solved from the predicted next handoff (real-time contract); "
                            "zero: the paper's idealized zero-latency mode")
    cilqr.add_argument("--warm-start", default="paper", choices=WARM_STARTS)
    cilqr.add_argument("--max-iterations", type=int, default=PlannerSettings.max_iterations)
    cilqr.add_argument("--wrench-weight", type=float, default=0.0,
                       help="weight of the realized-wrench error term [1/N^2] (0: the paper's cost)")
    cilqr.add_argument("--smoothing", type=float, default=rhno.ModelOptions.smoothing,
                       help="eps of the smoothed motor kink in the prediction model [N] (0: exact)")
    cilqr.add_argument("--thrust-margin", type=float, default=rhno.ModelOptions.thrust_margin,
                       help="idle band above the lower thrust bound that planner and allocator keep "
                            "u_cmd out of [N] (0: the paper's bounds)")
    cilqr.add_argument("--planner-threads", type=int, default=None,
                       help="threads sharing the planner's linearization (default: 2 in lockstep, 1 in real time)")
    cilqr.add_argument("--time-budget", type=float, default=None, help="per-solve time budget [s]")
    _add_log_options(run, serve=False)
    _add_realism_options(run)
    _add_failure_options(run)
    _add_thrust_gain_options(run)
    _add_gyro_filter_options(run)
    run.set_defaults(func=_cmd_run)

    serve = sub.add_parser("serve", help="run the vehicle in real time on MAVLink (UDP), for any ground station")
    serve.add_argument("--allocator", default="mbno",
                       help=f"one of: {', '.join(ALLOCATORS)} (switchable in flight: CA_ALLOCATOR)")
    serve.add_argument("--vehicle", default="omniocta")
    serve.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    serve.add_argument("--lockstep", action="store_true",
                       help="the loop waits for every CiLQR plan (no late plans; --speed paces it when it can)")
    serve.add_argument("--low-latency-idle", action="store_true", help=LOW_LATENCY_IDLE_HELP)
    serve.add_argument("--bridge", default="thread", choices=("thread", "process"),
                       help="run the MAVLink bridge in a thread of the flight-stack process, or in a process "
                            "of its own (never holding the loop's GIL)")
    serve.add_argument("--host", default="127.0.0.1", help="address of the ground station / API client")
    serve.add_argument("--bind", default="127.0.0.1", help="address to listen on (0.0.0.0 for other machines)")
    serve.add_argument("--gcs-port", type=int, default=14550)
    serve.add_argument("--gcs-local-port", type=int, default=18570)
    serve.add_argument("--api-port", type=int, default=14540)
    serve.add_argument("--api-local-port", type=int, default=14580)
    serve.add_argument("--sysid", type=int, default=1)
    serve.add_argument("--compid", type=int, default=1)
    serve.add_argument("--tlog", default=None, help="telemetry log (default runs/tlogs/sitl-<time>.tlog)")
    serve.add_argument("--load-params", default=None, help="QGroundControl .params file to apply at start")
    serve.add_argument("--save-params", default=None, help="write the parameters here on exit")
    serve.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    serve.add_argument("--quiet", action="store_true")
    viz = serve.add_argument_group("3D view (Rerun; the viz extra, docs/viz.md)")
    viz.add_argument("--viz", action="store_true",
                     help="stream the vehicle live to a Rerun web viewer served on --viz-web-port (prints its URL)")
    viz.add_argument("--viz-grpc-port", type=int, default=9876, help="Rerun's gRPC port (default 9876)")
    viz.add_argument("--viz-web-port", type=int, default=9090, help="the web viewer's HTTP port (default 9090)")
    viz.add_argument("--viz-rrd", default=None, metavar="FILE", help="also record the live view to this .rrd file")
    _add_log_options(serve, serve=True)
    _add_realism_options(serve)
    _add_failure_options(serve)
    serve.set_defaults(func=_cmd_serve)
    _add_security_options(sub, serve)

    # --- sweep: campaigns over scenarios, conditions, seeds and allocators (sitl/sweep) ---
    from sitl.sweep.cli import add_sweep_parser
    add_sweep_parser(sub)
    _add_capability_parser(sub)
    from sitl.replay import add_replay_parser
    add_replay_parser(sub)
    return parser


# --- capability: hover and wrench reach with failed motors (docs/capability.md) ---
def _add_capability_parser(sub: argparse._SubParsersAction) -> None:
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
    cap.set_defaults(func=_cmd_capability)


def _cmd_capability(args: argparse.Namespace) -> int:
    import json

    from flightstack.analysis.capability import (CapabilityError, format_reach_table, format_survey_table,
                                                 vehicle_capability)
    if args.json is not None and not _writable_parent(args.json):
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


# --- ULog flight logs (docs/logging.md) ---
def _add_log_options(parser: argparse.ArgumentParser, serve: bool) -> None:
    group = parser.add_argument_group("flight log (ULog, PX4's format)")
    group.add_argument("--log-profile", default="default", choices=tuple(PROFILE_NAMES),
                       help="default: PX4's default topics and rates; high-rate: also attitude, rates, "
                            "allocator command and status every tick (500 Hz). Serve: also SDLOG_PROFILE")
    if serve:
        group.add_argument("--log-dir", default=DEFAULT_LOG_DIR,
                           help=f"one ULog per flight (arm to disarm) as DIR/YYYY-MM-DD/HH_MM_SS.ulg, "
                                f"downloadable over MAVLink (default {DEFAULT_LOG_DIR}; '' turns logging off)")


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        validate_options(args)
        return args.func(args)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""``python -m sitl serve``: the vehicle in real time on MAVLink (UDP), for any ground station."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightstack.vehicle.params import VehicleConfigError, load_vehicle

from sitl.cli.options import (FAILURE_CHECKS, LOW_LATENCY_IDLE_HELP, MAVLINK_ID, PORT, POSITIVE, CliError,
                              OptionCheck, add_failure_options, add_log_options, add_realism_options,
                              failure_options, is_address, realism_options, writable_parent)
from flightstack.logging.logger import LogDirError, check_log_dir
from sitl.progress import ProgressLine
from sitl.runner import ALLOCATORS

#: serve's options that can hold a bad value (choices are argparse's own check)
OPTION_CHECKS: list[OptionCheck] = [
    ("speed", *POSITIVE), ("duration", *POSITIVE),
    ("gcs_port", *PORT), ("gcs_local_port", *PORT), ("api_port", *PORT), ("api_local_port", *PORT),
    ("sysid", *MAVLINK_ID), ("compid", *MAVLINK_ID),
    ("host", is_address, "an IPv4 address or host name"), ("bind", is_address, "an IPv4 address or host name"),
    ("load_params", lambda p: Path(p).is_file(), "an existing QGroundControl .params file"),
    ("save_params", writable_parent, "a file in a writable directory"),
    ("tlog", writable_parent, "a file in a writable directory"),
    ("viz_grpc_port", *PORT), ("viz_web_port", *PORT),
    ("viz_rrd", writable_parent, "a file in a writable directory"),
    *FAILURE_CHECKS,
]


def add_parser(sub: argparse._SubParsersAction) -> None:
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
    add_log_options(serve, serve=True)
    add_realism_options(serve)
    add_failure_options(serve)
    signing = serve.add_argument_group("MAVLink 2 signing (docs/security.md)")
    signing.add_argument("--signing-key", default=None, metavar="FILE",
                         help="sign outgoing packets and check incoming signatures with this key file "
                              "(python -m sitl keygen FILE)")
    signing.add_argument("--signed-only", action="store_true",
                         help="reject unsigned packets (but HEARTBEAT and radio status): commands, setpoints, "
                              "parameter and mission traffic must be signed")
    serve.set_defaults(func=cmd_serve, option_checks=OPTION_CHECKS, cross_check=check_serve_options)


def check_serve_options(args: argparse.Namespace) -> None:
    """The checks across serve's options (CliError)."""
    if args.gcs_local_port == args.api_local_port:
        raise CliError(f"--gcs-local-port and --api-local-port must differ, both are {args.gcs_local_port}")
    if args.signed_only and args.signing_key is None:
        raise CliError("--signed-only needs --signing-key FILE")
    if args.signing_key is not None:
        load_signing_key(args.signing_key)


def cmd_serve(args: argparse.Namespace) -> int:
    import signal

    from flightstack.allocation import ALLOCATOR_NAMES
    from sitl.serve import ServeConfig, SitlServer

    if args.allocator not in ALLOCATOR_NAMES:
        raise CliError(f"unknown allocator {args.allocator!r}; choose from {', '.join(ALLOCATOR_NAMES)}")
    if not args.speed > 0:
        raise CliError(f"--speed must be > 0, got {args.speed}")
    realism = realism_options(args)
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleConfigError as exc:
        raise CliError(f"vehicle: {exc}") from None
    failures = failure_options(args, vehicle)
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
          f"sysid {args.sysid}; signing {signing_mode(args)}; tlog {tlog}; flight logs {args.log_dir or 'off'}. "
          "Ctrl-C stops.", flush=True)
    view = start_live_view(server, args) if args.viz else None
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


def start_live_view(server, args: argparse.Namespace):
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


def load_signing_key(path: str) -> None:
    from mavlink_bridge.signing import SigningKeyError, load_key_file
    try:
        load_key_file(path)
    except SigningKeyError as exc:
        raise CliError(str(exc)) from None


def signing_mode(args: argparse.Namespace) -> str:
    return "required" if args.signed_only else ("on" if args.signing_key else "off")

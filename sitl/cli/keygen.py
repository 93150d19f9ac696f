"""``python -m sitl keygen FILE``: a MAVLink 2 signing key file (docs/security.md)."""

from __future__ import annotations

import argparse

from sitl.cli.options import CliError


def add_parser(sub: argparse._SubParsersAction) -> None:
    keygen = sub.add_parser("keygen", help="make a MAVLink 2 signing key file (32 bytes, mode 0600)")
    keygen.add_argument("file")
    keygen.add_argument("--passphrase", default=None,
                        help="derive the key as MAVProxy's 'signing setup PASSPHRASE' does (SHA-256) "
                             "instead of drawing it at random")
    keygen.add_argument("--force", action="store_true", help="replace an existing file")
    keygen.set_defaults(func=cmd_keygen)


def cmd_keygen(args: argparse.Namespace) -> int:
    from mavlink_bridge.signing import SigningKeyError, generate_key_file
    try:
        generate_key_file(args.file, args.passphrase, overwrite=args.force)
    except SigningKeyError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote a 32-byte MAVLink signing key to {args.file} (mode 0600); "
          f"serve with: python -m sitl serve --signing-key {args.file} [--signed-only]")
    return 0

#!/usr/bin/env python3
"""Write the parameter reference of a served vehicle, ``docs/parameters.md``, from the parameter
table itself (``sitl.serve.SitlServer.params``: name, type, default, range, unit, description), so
that the documentation cannot drift from what a ground station reads.

    python tools/gen_params.py [--out docs/parameters.md] [--check]

``--check`` exits 1 when the file differs from what would be written (the test suite runs it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightstack.vehicle import load_vehicle  # noqa: E402
from mavlink_bridge.params import MAV_PARAM_TYPE_INT32  # noqa: E402
from sitl.serve import ServeConfig, SitlServer  # noqa: E402

HEADER = """# Parameters

Every parameter a ground station reads from `python -m sitl serve` (PARAM protocol; QGroundControl's
`.params` files with `--load-params` / `--save-params`), with its default for the OmniOcta, range,
unit and meaning. Generated from the served parameter table by `python tools/gen_params.py`; do not
edit by hand (`tests/test_params_doc.py` fails when this file and the table disagree).

| name | type | default | min | max | unit | description |
|---|---|---|---|---|---|---|
"""


def _number(value: float, is_int: bool) -> str:
    return str(int(value)) if is_int else f"{value:.6g}"


def render() -> str:
    server = SitlServer(load_vehicle(), ServeConfig(gcs_port=0, gcs_local_port=0, api_port=0, api_local_port=0))
    try:
        rows = []
        for name in server.params.names():
            p = server.params.get(name)
            is_int = p.type == MAV_PARAM_TYPE_INT32
            rows.append(f"| `{p.name}` | {'INT32' if is_int else 'REAL32'} | {_number(p.value, is_int)} | "
                        f"{_number(p.minimum, is_int)} | {_number(p.maximum, is_int)} | {p.unit or '-'} | {p.description} |")
    finally:
        server.bridge.stop()
    return HEADER + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "docs" / "parameters.md"))
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    text = render()
    out = Path(args.out)
    if args.check:
        current = out.read_text() if out.exists() else ""
        if current != text:
            print(f"{out} is out of date: run python tools/gen_params.py", file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where the tests find the repository's files (the tests live at several depths under tests/), and
the command-line tools of the packages they read the outputs with."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

#: the checkout's root, its tests, their stored data, and the tools/ scripts
REPO = Path(__file__).resolve().parents[1]
TESTS = REPO / "tests"
DATA = TESTS / "data"
TOOLS = REPO / "tools"


def pyulog_cli(tool: str) -> str:
    """The path of one of pyulog's command-line tools (ulog_info, ulog2csv), beside this Python or on
    PATH; the test skips with the reason where it is not installed."""
    path = Path(sys.executable).with_name(tool)
    found = str(path) if path.exists() else shutil.which(tool)
    if found is None:
        pytest.skip(f"{tool} (pyulog's command-line tool) is not on the path")
    return found

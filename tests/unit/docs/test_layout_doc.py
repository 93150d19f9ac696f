"""docs/layout.md lists every module of the three packages (a new or moved module must say what it is)."""

import subprocess

from repo import REPO


def test_every_module_is_in_the_layout_page():
    text = (REPO / "docs" / "layout.md").read_text()
    files = subprocess.run(["git", "ls-files", "flightstack", "sitl", "mavlink_bridge"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    modules = [f for f in files if f.endswith(".py") and not f.endswith(("__init__.py", "__main__.py"))
               and "/generated/" not in f and "/derivation/" not in f]
    assert len(modules) > 100
    missing = [m for m in modules if f"`{m}`" not in text]
    assert not missing, f"docs/layout.md does not list {missing}"

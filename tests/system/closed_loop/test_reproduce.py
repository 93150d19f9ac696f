"""tools/reproduce_paper.py: a shortened run writes every file, with finite numbers and proper figures."""

import json
import math
import sys

import numpy as np
import pytest

from repo import TOOLS

sys.path.insert(0, str(TOOLS))
import reproduce_paper  # noqa: E402

FIGURES = ["fig2_reference", "fig3_u_act_mbno", "fig4_u_act_cilqr", "fig5_errors", "fig6_delta_u"]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert reproduce_paper.main(["--out", str(out), "--duration", "1.2", "--quiet"]) == 0
    return out


def test_every_file_is_written(out):
    for name in FIGURES:
        for ext in ("png", "pdf"):
            assert (out / f"{name}.{ext}").stat().st_size > 1000, name
    for alloc in ("mbno", "cilqr"):
        assert (out / alloc / "log.npz").exists() and (out / alloc / "metrics.json").exists()


def test_table_parses_with_finite_numbers(out):
    table = (out / "table.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| metric")]
    parsed = {}
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        parsed[cells[0]] = cells[1:]
    for label in ("Mean pos [m]", "RMS pos [m]", "Mean ori, Euler [rad]", "RMS ori, geodesic [rad]",
                  "u_act total variation, 30-37 s [N]"):
        ours_cilqr, ours_mbno = parsed[label][0], parsed[label][2]
        assert math.isfinite(float(ours_cilqr)) and math.isfinite(float(ours_mbno)), label
    assert float(parsed["Mean pos [m]"][1]) == 0.0038 and float(parsed["Mean pos [m]"][3]) == 0.0095
    results = json.loads((out / "results.json").read_text())
    assert results["ours"]["cilqr"]["planner_windows"] == 30
    assert results["duration_s"] == 1.2


def test_figures_have_expected_axes_and_one_line_per_motor(out):
    logs = {a: dict(np.load(out / a / "log.npz")) for a in ("mbno", "cilqr")}
    figs = reproduce_paper.figures(logs)
    for name in ("fig3_u_act_mbno", "fig4_u_act_cilqr"):
        ax = figs[name].axes[0]
        assert len(ax.lines) == 8 and ax.get_xlabel() == "t [s]" and "u_{act}" in ax.get_ylabel()
    assert len(figs["fig6_delta_u"].axes) == 8
    for ax in figs["fig6_delta_u"].axes:
        assert len(ax.lines) == 2                    # MBNO and CiLQR
    assert len(figs["fig5_errors"].axes) == 6
    assert len(figs["fig2_reference"].axes) == 2 and len(figs["fig2_reference"].axes[0].lines) == 3

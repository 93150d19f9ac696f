"""docs/paper/table.md: every "ours" cell is the committed run's metric as printed (within half a unit
of its last printed digit), and the headline metrics recomputed here from the committed logs with
plain numpy and scipy (independently of sitl.metrics) agree with them."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from repo import REPO

PAPER_DIR = REPO / "docs" / "paper"
#: Table row label -> metric key (the rows the runs' metrics fill).
ROWS = {
    "Mean pos [m]": "pos_err_mean_m", "RMS pos [m]": "pos_err_rms_m",
    "Mean ori, Euler [rad]": "ori_err_euler_mean_rad", "RMS ori, Euler [rad]": "ori_err_euler_rms_rad",
    "Mean ori, Euler pre-wrap [rad]": "ori_err_euler_prewrap_mean_rad",
    "RMS ori, Euler pre-wrap [rad]": "ori_err_euler_prewrap_rms_rad",
    "Mean ori, geodesic [rad]": "ori_err_geodesic_mean_rad", "RMS ori, geodesic [rad]": "ori_err_geodesic_rms_rad",
    "u_act total variation [N]": "u_act_tv_total", "u_act total variation, 30-37 s [N]": "u_act_tv_30_37s_total",
    "ticks with a motor at zero": "ticks_with_motor_at_zero",
}
COLUMNS = {"cilqr": 0, "mbno": 2}           # "ours" columns after the label


def table() -> dict[str, list[str]]:
    rows = {}
    for line in (PAPER_DIR / "table.md").read_text().splitlines():
        if line.startswith("| ") and not line.startswith("| metric"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def half_unit(cell: str) -> float:
    """Half a unit of the cell's last printed digit."""
    return 0.5 * 10.0 ** -(len(cell.split(".")[1]) if "." in cell else 0)


def metrics(alloc: str) -> dict:
    return json.loads((PAPER_DIR / alloc / "metrics.json").read_text())


@pytest.mark.parametrize("alloc", COLUMNS)
def test_ours_cells_are_the_runs_metrics_as_printed(alloc):
    rows, m = table(), metrics(alloc)
    results = json.loads((PAPER_DIR / "results.json").read_text())["ours"][alloc]
    for label, key in ROWS.items():
        cell = rows[label][COLUMNS[alloc]]
        assert abs(float(cell) - m[key]) <= half_unit(cell) * (1 + 1e-9), (alloc, label, cell, m[key])
        assert results[key] == m[key], (alloc, key)


@pytest.mark.parametrize("alloc", COLUMNS)
def test_headline_metrics_recomputed_from_the_logs(alloc):
    with np.load(PAPER_DIR / alloc / "log.npz") as log:
        pos_err = np.linalg.norm(log["position"] - log["ref_position"], axis=1)
        rel = np.einsum("nji,njk->nik", log["ref_attitude"], log["attitude"])       # R_ref^T R
        angle = Rotation.from_matrix(rel).magnitude()
        u_act = log["u_act"]
    m = metrics(alloc)
    assert math.isclose(pos_err.mean(), m["pos_err_mean_m"], rel_tol=1e-9)
    assert math.isclose(np.sqrt(np.mean(pos_err ** 2)), m["pos_err_rms_m"], rel_tol=1e-9)
    assert math.isclose(angle.mean(), m["ori_err_geodesic_mean_rad"], rel_tol=1e-6)
    assert math.isclose(np.sqrt(np.mean(angle ** 2)), m["ori_err_geodesic_rms_rad"], rel_tol=1e-6)
    assert math.isclose(np.abs(np.diff(u_act, axis=0)).sum(), m["u_act_tv_total"], rel_tol=1e-9)

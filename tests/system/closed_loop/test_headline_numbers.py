"""README's Table I, cell by cell, against the paper scenario flown now by today's code.

Both allocators fly the full 60 s paper scenario in lockstep (deterministic); every "ours" cell of the
README's table must equal the run's metric to the precision it is printed with (half a unit of its last
digit), so that a change that moves a headline number fails here until the README says so. The planner's
solve-time row is wall-clock and left out."""

import re

import pytest
from repo import REPO

README = REPO / "README.md"

#: README row label -> the metric keys its cell holds ("a / b" cells hold two).
ROWS = {
    "mean position error [m]": ("pos_err_mean_m",),
    "RMS position error [m]": ("pos_err_rms_m",),
    "mean orientation error, Euler [rad]": ("ori_err_euler_mean_rad",),
    "RMS orientation error, Euler [rad]": ("ori_err_euler_rms_rad",),
    "mean / RMS orientation error, Euler pre-wrap [rad]": ("ori_err_euler_prewrap_mean_rad",
                                                           "ori_err_euler_prewrap_rms_rad"),
    "mean / RMS orientation error, geodesic [rad]": ("ori_err_geodesic_mean_rad", "ori_err_geodesic_rms_rad"),
    "u_act total variation, all / 30-37 s [N]": ("u_act_tv_total", "u_act_tv_30_37s_total"),
    "ticks with a motor at zero (of 30,000)": ("ticks_with_motor_at_zero",),
}
COLUMNS = {"cilqr": 0, "mbno": 2}          # the "ours" columns after the label


def readme_table() -> dict[str, list[str]]:
    rows = {}
    for line in README.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("| ") else []
        if cells and cells[0] in ROWS:
            rows[cells[0]] = cells[1:]
    missing = ROWS.keys() - rows.keys()
    assert not missing, f"README's Table I lacks rows {sorted(missing)}"
    return rows


def printed_numbers(cell: str) -> list[str]:
    """'**0.0038**' -> ['0.0038']; '325 / 80' -> ['325', '80']; '**0** (thrust margin ...)' -> ['0'];
    '30,000' -> ['30000']."""
    values = []
    for part in cell.split(" / "):
        match = re.match(r"\**([0-9][0-9,]*(?:\.[0-9]+)?)", part.strip())
        assert match, f"no number in {cell!r}"
        values.append(match.group(1).replace(",", ""))
    return values


def half_unit(printed: str) -> float:
    return 0.5 * 10.0 ** -(len(printed.split(".")[1]) if "." in printed else 0)


@pytest.fixture(scope="module")
def flown():
    from sitl.runner import run_scenario
    return {alloc: run_scenario("paper", alloc).metrics for alloc in COLUMNS}


@pytest.mark.slow
@pytest.mark.parametrize("alloc", COLUMNS)
def test_readme_table_one_is_what_the_code_flies_today(alloc, flown):
    rows, metrics = readme_table(), flown[alloc]
    checked = 0
    for label, keys in ROWS.items():
        printed = printed_numbers(rows[label][COLUMNS[alloc]])
        assert len(printed) == len(keys), (label, printed)
        for value, key in zip(printed, keys):
            assert abs(metrics[key] - float(value)) <= half_unit(value) + 1e-12, \
                f"{label} ({alloc}): README says {value}, the run gives {metrics[key]:.6g}"
            checked += 1
    assert checked == 11


def test_printed_numbers_parses_every_cell_shape():
    assert printed_numbers("**0.0038**") == ["0.0038"]
    assert printed_numbers("325 / 80") == ["325", "80"]
    assert printed_numbers("**0** (thrust margin 0.5 N; 11,812 without)") == ["0"]
    assert printed_numbers("30,000") == ["30000"]
    assert half_unit("0.0038") == 0.00005 and half_unit("325") == 0.5

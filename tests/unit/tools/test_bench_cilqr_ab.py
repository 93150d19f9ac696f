"""tools/bench_cilqr_ab.py's worker protocol: a worker imports its own tree's flightstack, answers a
solve with the cost IPOPT found on the stored problem, exits when its stdin closes, and a worker that
dies gives a one-line error with its stderr instead of a hang."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from repo import REPO

ROOT = REPO
_spec = importlib.util.spec_from_file_location("bench_cilqr_ab", ROOT / "tools" / "bench_cilqr_ab.py")
ab = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ab)


def _config(tmp_path: Path) -> dict:
    path = tmp_path / "snapshots.npz"
    ab.save_snapshots(path, ab.snapshots(None, []))      # the stored problem only (thrust margin 0)
    budget = ab.PlannerSettings()
    return {"snapshots": str(path), "ocp_fields": ab.OCP_FIELDS, "split": ab.SPLIT, "dense_backward_pass": False,
            "budget": {"max_iterations": budget.max_iterations, "max_outer": budget.max_outer},
            "converged": ab.CONVERGED}


def test_worker_reaches_the_ipopt_optimum_and_exits_on_eof(tmp_path):
    worker = ab.Worker("B", ROOT, _config(tmp_path))
    try:
        budget = worker.request(0, threads=1, converge=False)
        converged = worker.request(0, threads=1, converge=True)
    finally:
        worker.close()
    assert worker._process.returncode == 0
    assert 0 < budget["iterations"] <= ab.PlannerSettings().max_iterations
    assert set(budget["ms"]) == {"total", *ab.SPLIT} and all(np.isfinite(v) and v >= 0 for v in budget["ms"].values())
    assert budget["ms"]["total"] > 0
    ipopt = float(np.load(ab.STORED)["ipopt_cost"])
    assert abs(converged["cost"] - ipopt) <= 1e-6 * ipopt, (converged["cost"], ipopt)


def test_worker_imports_its_own_tree_and_its_crash_is_reported(tmp_path):
    tree = tmp_path / "tree"
    (tree / "flightstack").mkdir(parents=True)
    (tree / "flightstack" / "__init__.py").write_text("raise ImportError('the fake tree was imported')\n")
    with ab.Worker("A", tree, _config(tmp_path)) as worker:
        with pytest.raises(ab.WorkerError) as failure:
            worker.request(0, threads=1, converge=False)
    message = str(failure.value)
    assert "\n" not in message and "exited with code 1" in message
    assert "ImportError: the fake tree was imported" in message

"""The prediction model's per-step functions allocate nothing.

numba heap-allocates every array a compiled function creates, and the allocations, their zeroing
and their reference counts were a third of a linearization (44 arrays per step). The model now
writes into arrays its caller owns (``*_into`` equations, the solver's ``work`` scratch vector); this
counts the NRT allocations of the solver's own kernels on the paper's stored problem, so that a
small array creeping back into stage or derivatives fails here rather than only in a benchmark.
"""

import json
import os
import subprocess
import sys

from repo import REPO

ROOT = REPO

_PROBE = r"""
import json, sys
import numpy as np
from numba.core.runtime import rtsys
from flightstack import cilqr
from flightstack.planning import rhno
from flightstack.estimation.thrust_gain import prior_gain_std
from flightstack.vehicle.params import load_vehicle

vehicle = load_vehicle()
data = np.load(sys.argv[1])
# Every optional cost term on (the gain-leakage term at the planner's prior variances): their code runs too.
P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0, leak_weight=1.0),
                     gain_variance=prior_gain_std(vehicle.rotor_count) ** 2)
problem = rhno.problem(vehicle)
T = data["stage"].shape[0]
solver = cilqr.Solver(problem, T, cilqr.Settings(threads=1, max_iterations=2))
solver.solve(data["x_start"], data["controls_init"], data["stage"], P)     # compiles; a real iterate
k = problem.kernels
U, X, C, AUX = solver.traj
Un, Xn, Cn, AUXn = solver.trial
S = np.ascontiguousarray(data["stage"])
no_gain = np.zeros((0,) + solver.K.shape[1:])

def count(kernel, *args):
    # NRT allocations of one call, less the one meminfo numba makes for each array argument.
    kernel(*args)
    before = rtsys.get_allocation_stats().alloc
    kernel(*args)
    arrays = sum(isinstance(a, np.ndarray) for a in args)
    return rtsys.get_allocation_stats().alloc - before - arrays

print(json.dumps({
    "T": T,
    "linearize": count(k["LINEARIZE"], X, U, S, P, solver.lam, solver.mu, C, AUX, *solver.lq, solver.lxT,
                       solver.lxxT, 0, T),
    "rollout": count(k["ROLLOUT"], data["x_start"], U, S, P, solver.lam, solver.mu, X, no_gain, solver.d, 0.0,
                     Un, Xn, Cn, AUXn, solver.lxT, solver.lxxT),
}))
"""


def test_stage_and_derivatives_allocate_nothing_per_step():
    env = dict(os.environ, NUMBA_NRT_STATS="1", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", _PROBE, str(ROOT / "tests" / "data" / "rhno_ocp_paper_t34s.npz")],
                         capture_output=True, text=True, env=env, timeout=600, check=True)
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    T = counts["T"]
    # Linearization: one scratch vector per step (prange's steps share nothing), nothing else.
    assert counts["linearize"] <= T, counts
    # Open-loop rollout: one scratch vector for the whole horizon; the stage itself allocates nothing.
    assert counts["rollout"] <= 1, counts

"""A general constrained iLQR solver: augmented Lagrangian around iLQR (ALTRO-style CiLQR).

Vehicle-independent: it knows nothing of rotors or allocation. A problem is four compiled
functions with fixed signatures (``problem.py``); ``make_problem`` binds the solver's kernels to
them (``kernels.py``); ``Solver`` (``solver.py``) runs a whole solve inside one compiled ``nogil``
call, so that a planner thread holds the GIL only to hand buffers over.

Layout, after Crocoddyl's SolverAbstract:

- ``problem.py``: the problem contract (signatures, ``Problem``, ``make_problem``);
- ``kernels.py``: the named steps, compiled: ``rollout``, ``linearize``, ``compute_direction``
  (the regularized backward pass, ``backward_pass`` compiled for the problem's sizes, the dense
  ``backward_pass_dense`` its reference), ``linearize_and_direction`` (the two overlapped on two
  threads), ``try_step`` (the line search), ``update_multipliers``, ``stopping_criteria``, and
  ``solve`` composing them;
- ``solver.py``: ``Settings`` (every threshold named), ``Status``, ``Result``, ``Solver`` (compiled
  solve; with a per-iteration ``callback`` the same steps are driven from Python, the reference
  path the compiled one is tested against).
"""

from flightstack.cilqr.problem import (DERIVATIVES_SIG, DIFFERENCE_SIG, STAGE_SIG, TERMINAL_SIG, Problem,
                      compile_problem_function, make_problem, source_version)
from flightstack.cilqr.solver import IterationInfo, Result, Settings, Solver, Status, clock

__all__ = ["DERIVATIVES_SIG", "DIFFERENCE_SIG", "STAGE_SIG", "TERMINAL_SIG", "Problem", "IterationInfo",
           "Result", "Settings", "Solver", "Status", "clock", "compile_problem_function", "make_problem",
           "source_version"]

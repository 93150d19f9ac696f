"""numba's compile options for the whole flight stack, and which kernels release the GIL.

A compiled call that releases the GIL hands it to any Python thread that is waiting for it, and on
its way back the caller waits until that thread gives it up again (at the latest after
``sys.getswitchinterval()``). The 500 Hz loop calls a few dozen kernels per tick, each taking
microseconds, and the MAVLink bridge thread took the GIL at each of them: with the loop's kernels
keeping the GIL instead, the tick p99 of ``tools/rt_budget.py --allocator cilqr --client --duration 60``
went from 0.48 / 0.46 ms to 0.30 / 0.30 ms (two interleaved pairs on one machine) and the
setpoint stage's p99 from 0.29 / 0.21 ms to 0.15 / 0.15 ms. So only the CiLQR solve, milliseconds
long on the planner thread, releases the GIL; everything else, the planner's short calls included,
keeps it.
"""

#: Every kernel but the solver's: keeps the GIL (microseconds; see the module docstring).
KERNEL = dict(cache=True, nogil=False)
#: The CiLQR solver's kernels: release the GIL (a solve takes milliseconds, the loop runs meanwhile).
SOLVER_KERNEL = dict(cache=True, nogil=True)

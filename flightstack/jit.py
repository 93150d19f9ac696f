"""numba's compile options for the whole flight stack, and which kernels release the GIL.

A compiled call that releases the GIL hands it to any Python thread that is waiting for it, and on
its way back the caller waits until that thread gives it up again (at the latest after
``sys.getswitchinterval()``). The 500 Hz loop calls a few dozen kernels per tick, each taking
microseconds, and the MAVLink bridge thread took the GIL at each of them: with the loop's kernels
keeping the GIL instead, the tick p99 of ``tools/rt_budget.py --allocator cilqr --client --duration 60``
went from 0.48 / 0.46 ms to 0.30 / 0.30 ms (two interleaved pairs on one machine) and the
setpoint stage's p99 from 0.29 / 0.21 ms to 0.15 / 0.15 ms. So only the planner thread's long
calls release the GIL: the CiLQR solve (milliseconds) and the shaper's reference rows over the
horizon (0.19 ms for 320 rows); everything else keeps it, the planner's short calls included (its
20-step prediction, 0.02 ms, and the paper trajectory's rows, 0.03 ms, which the loop also calls for
one row).
"""

#: Every kernel but the planner's long ones: keeps the GIL (microseconds; see the module docstring).
KERNEL = dict(cache=True, nogil=False)
#: The planner thread's long kernels (the CiLQR solve, the shaper's horizon rows): release the GIL,
#: so that the loop runs meanwhile.
PLANNER_KERNEL = dict(cache=True, nogil=True)

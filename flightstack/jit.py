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

``CompileWatch`` tells a console what is compiling (a first run compiles every kernel; later runs
load them from numba's disk cache, which raises no compile event).
"""

from __future__ import annotations

from typing import Callable

from numba.core import event

#: Every kernel but the planner's long ones: keeps the GIL (microseconds; see the module docstring).
KERNEL = dict(cache=True, nogil=False)
#: The planner thread's long kernels (the CiLQR solve, the shaper's horizon rows): release the GIL,
#: so that the loop runs meanwhile.
PLANNER_KERNEL = dict(cache=True, nogil=True)


class CompileWatch:
    """Counts numba's compilations in this process (any thread) and names the latest one.

    A context manager (registered with numba's event API while inside). ``on_compile(name)`` is
    told of each compilation as it starts. A kernel loaded from the cache raises no event.
    """

    def __init__(self, on_compile: Callable[[str], None] | None = None) -> None:
        self.count = 0
        self.current: str | None = None
        self.on_compile = on_compile
        self._listener = _CompileListener(self)

    def __enter__(self) -> CompileWatch:
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc) -> None:
        event.unregister("numba:compile", self._listener)

    def started(self, name: str) -> None:
        self.count += 1
        self.current = name
        if self.on_compile is not None:
            self.on_compile(name)


class _CompileListener(event.Listener):
    def __init__(self, watch: CompileWatch) -> None:
        self.watch = watch

    def on_start(self, ev: event.Event) -> None:
        dispatcher = ev.data.get("dispatcher")
        self.watch.started(getattr(getattr(dispatcher, "py_func", None), "__name__", "?"))

    def on_end(self, ev: event.Event) -> None:
        pass

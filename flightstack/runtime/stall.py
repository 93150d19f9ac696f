"""Stall injection: a busy wait in one stage of the loop, for testing a real-time budget test.

A budget check is only worth its verdict if a slow stage fails it. ``inject_stall(stack, "controller",
5e-4)`` makes every call of that stage's part busy-wait 0.5 ms more, holding the GIL as slow Python or
compiled code would, so that ``tools/rt_budget.py --inject-stall controller:0.5`` and the realtime tests
can show which check catches it. The stage's perf counter (``FlightStack.perf``) then measures the stall
with the stage, since the wrapper is what the tick calls.
"""

from __future__ import annotations

import time
from typing import Any, Callable

from flightstack.runtime.loop import TICK_STAGES, FlightStack

#: The part of the flight stack and the method of it that each timed stage of ``FlightStack.tick``
#: calls (the "handoff" stage is the planner's ``reference``: with no planner it runs nothing; the
#: "thrust_gain" stage is the motor-gain estimator's update, which runs while THR_EST_EN is not 0).
STAGE_CALLS: dict[str, tuple[str, str]] = {
    "estimator": ("estimator", "update"),
    "setpoint": ("setpoint_source", "update"),
    "controller": ("controller", "update"),
    "handoff": ("reference_source", "reference"),
    "allocator": ("allocator", "update"),
    "thrust_gain": ("thrust_gain", "update"),
}
assert set(STAGE_CALLS) == set(TICK_STAGES) - {"tick"}, "every timed stage has its call"


def busy_wait(seconds: float) -> None:
    """Spin for ``seconds`` on the monotonic clock (keeps the GIL: a slow stage does too)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def parse_stall(spec: str) -> tuple[str, float]:
    """'STAGE:MS' -> (stage, seconds). ValueError naming the stages or the bad number."""
    stage, sep, ms = spec.partition(":")
    if stage not in STAGE_CALLS or not sep:
        raise ValueError(f"stall must be STAGE:MS with STAGE one of {', '.join(STAGE_CALLS)}, got {spec!r}")
    try:
        value = float(ms)
    except ValueError:
        raise ValueError(f"stall duration must be a number of milliseconds, got {ms!r}") from None
    if not 0 < value < 1000:
        raise ValueError(f"stall duration must be in (0, 1000) ms, got {ms!r}")
    return stage, value * 1e-3


def inject_stall(stack: FlightStack, stage: str, seconds: float) -> None:
    """Make every later call of ``stage`` (a key of STAGE_CALLS) busy-wait ``seconds`` first.

    The part is the one the stack holds now (an allocator switched in flight afterwards is not
    stalled). ValueError when the stage has no part (the handoff without a planner)."""
    attribute, method = STAGE_CALLS[stage]
    part: Any = getattr(stack, attribute)
    if part is None:
        raise ValueError(f"stage {stage!r} runs nothing in this configuration (no {attribute}); "
                         "the handoff stage needs a planning allocator (cilqr)")
    call: Callable[..., Any] = getattr(part, method)

    def stalled(*args: Any, **kwargs: Any) -> Any:
        busy_wait(seconds)
        return call(*args, **kwargs)

    setattr(part, method, stalled)

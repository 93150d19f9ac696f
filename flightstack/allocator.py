"""The allocator stage, moved to ``flightstack.allocation.stage`` (PX4's control_allocator layout);
this name stays importable."""

from flightstack.allocation.stage import AllocatorStage  # noqa: F401

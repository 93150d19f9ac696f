"""Control effectiveness, moved to ``flightstack.allocation.effectiveness`` (PX4's control_allocator
layout); this name stays importable."""

from flightstack.allocation.effectiveness import (allocation_matrix, allocation_pinv, nullspace_basis,  # noqa: F401
                                       normalized_force_scale, positive_internal_force, rotor_moments)

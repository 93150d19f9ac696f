"""Every allocator in flight: a closed-loop hover in lockstep (exact wrench and bounds on every tick), and
served, the allocator chosen at start and switched by CA_ALLOCATOR over real MAVLink."""

import numpy as np
import pytest

from flightstack.allocation import ALLOCATOR_NAMES


# -- closed loop: every allocator holds a hover ------------------------------------------------------
@pytest.mark.parametrize("name", ALLOCATOR_NAMES)
def test_closed_loop_hover_holds_position(vehicle, name):
    """Released 14 cm and 3 degrees of yaw off the hover point, in lockstep: back within 1 cm in 3 s."""
    from flightstack.model.equations import so3_exp
    from sitl.runner import run_scenario
    from sitl.scenarios import Scenario, get_scenario
    hover = get_scenario("hover")
    start = hover.initial_position + np.array([0.1, -0.1, 0.0])
    released = Scenario("hover-release", "", hover.trajectory, 3.0, start, so3_exp(np.array([0.0, 0.0, 0.05])))
    result = run_scenario(released, name, vehicle=vehicle)
    error = np.linalg.norm(result.log["position"] - hover.initial_position, axis=1)
    assert np.all(np.isfinite(result.log["u_cmd"]))
    assert np.all(result.log["u_cmd"] >= vehicle.thrust_min) and np.all(result.log["u_cmd"] <= vehicle.thrust_max)
    made = result.log["u_cmd"] @ vehicle.allocation_matrix.T
    np.testing.assert_allclose(result.log["unallocated"], result.log["wrench_request"] - made, atol=1e-9)
    assert error[0] > 0.13
    assert np.max(error[-250:]) < 0.01, f"{name}: {np.max(error[-250:]):.4f} m off after 3 s"
    assert np.max(error) < 0.2


# -- selectable in flight: CA_ALLOCATOR over real MAVLink -------------------------------------------
def test_serve_starts_with_any_allocator_and_switches_by_parameter(tmp_path):
    import struct

    from mavlink_helpers import sim_wait, start_sitl, wait  # sets MAVLINK20 before pymavlink loads
    from pymavlink import mavutil
    server, gcs = start_sitl(tmp_path, allocator="asym1")
    try:
        wait(gcs, "HEARTBEAT", timeout=30)
        assert type(server.stack.allocator.algorithm).__name__ == "OneStepActuationAllocator"
        gcs.mav.param_request_read_send(1, 1, b"CA_ALLOCATOR", -1)
        v = wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "CA_ALLOCATOR", timeout=20)
        assert struct.unpack("<i", struct.pack("<f", v.param_value))[0] == ALLOCATOR_NAMES.index("asym1")
        wire = struct.unpack("<f", struct.pack("<i", ALLOCATOR_NAMES.index("seqdesat")))[0]
        gcs.mav.param_set_send(1, 1, b"CA_ALLOCATOR", wire, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "CA_ALLOCATOR", timeout=20)
        sim_wait(server, 0.1)
        assert type(server.stack.allocator.algorithm).__name__ == "SequentialDesaturationAllocator"
        assert server.stack.reference_source is None
        # one past the last allocator is refused
        wire = struct.unpack("<f", struct.pack("<i", len(ALLOCATOR_NAMES)))[0]
        gcs.mav.param_set_send(1, 1, b"CA_ALLOCATOR", wire, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
        assert "outside" in wait(gcs, "STATUSTEXT", timeout=20).text
        assert server.allocator == "seqdesat"
    finally:
        server.stop()
        gcs.close()

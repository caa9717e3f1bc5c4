"""The in-process fleet of `formation run --fast` (mission/app/inproc.py): frames and ground start."""
import numpy as np

from contracts.fleet import FleetSetpoint
from mission.app.inproc import InProcessFleet

from fastflights import scenario


def test_inprocess_fleet_frames_and_ground_start():
    sc = scenario("triangle", duration=5.0)
    fleet = InProcessFleet(sc)
    st = fleet.state()
    np.testing.assert_allclose(st.pos, sc.vehicles.spawn)                    # on the ground at spawn
    target = np.asarray(sc.vehicles.spawn) + [0.0, 2.0, 3.0]                  # 2 m north, 3 m up (ENU)
    zeros = np.zeros((3, 3))
    fleet.send(FleetSetpoint(pos=target, vel=zeros, acc=zeros))
    st = fleet.advance_to(6.0)
    assert abs(st.t - 6.0) < 1e-6
    np.testing.assert_allclose(st.pos, target, atol=0.1)

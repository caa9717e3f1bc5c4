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


def test_the_px4_sih_model_gets_its_drag_fed_forward_and_budgeted_as_over_mavlink():
    """`--fast` learns what `formation run` would over MAVLink: PX4 on the px4-sih model publishes
    1 m/s^2 per m/s (SIH_KDV / SIH_MASS), fed forward in the setpoint's acceleration; the ideal model
    and ArduCopter none. The coordinator's reference then budgets that drag in the tilt cone."""
    from mission.method.registry import make_controller

    drags = {(persona, airframe): InProcessFleet(scenario("triangle", **{"sim.persona": persona, "sim.airframe": airframe})).drag_per_s
             for persona, airframe in (("px4", "px4-sih"), ("px4", "ideal"), ("ardupilot", "arducopter-sitl"))}
    np.testing.assert_array_equal(drags["px4", "px4-sih"], [1.0, 1.0, 1.0])
    assert not drags["px4", "ideal"].any() and not drags["ardupilot", "arducopter-sitl"].any()
    sc = scenario("triangle", **{"sim.airframe": "px4-sih"})
    fleet = InProcessFleet(sc)
    vel = np.tile([2.0, 0.0, 0.0], (3, 1))
    fleet.send(FleetSetpoint(pos=np.asarray(sc.vehicles.spawn, dtype=float), vel=vel, acc=np.zeros((3, 3))))
    np.testing.assert_allclose(fleet._sp.acc, np.tile([0.0, 2.0, 0.0], (3, 1)))   # NED: east is y
    assert make_controller(sc, fleet.state().pos, drag_per_s=fleet.drag_per_s)._kernel_limits[3] == 1.0


def test_gps_noise_is_on_the_reported_positions_seeded_as_sim_vehicles_telemetry():
    sc = scenario("triangle", **{"sim.gps_noise": 0.3})
    a, b = InProcessFleet(sc), InProcessFleet(sc)
    reported = np.array([a.state().pos for _ in range(400)])              # on the ground at spawn
    np.testing.assert_allclose(reported.std(axis=0), 0.3, rtol=0.15)
    np.testing.assert_allclose(reported.mean(axis=0), sc.vehicles.spawn, atol=0.06)
    np.testing.assert_array_equal(np.array([b.state().pos for _ in range(400)]), reported)
    np.testing.assert_array_equal(a.quads.pos, 0.0)                        # the vehicles themselves stand still

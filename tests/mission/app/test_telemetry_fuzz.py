"""Property tests: garbage telemetry from one vehicle is never followed and never crashes the loop."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from contracts.fleet import FleetState
from mission.app.runner import sanitize
from mission.config.load import load_scenario
from mission.method.registry import make_controller

SCENARIO = load_scenario("configs/pentagon.yaml")
N = SCENARIO.vehicles.count
garbage = st.one_of(st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.floats(1e5, 1e300),
                    st.floats(-1e300, -1e5))


@settings(max_examples=60, deadline=None)
@given(vehicle=st.integers(0, N - 1), field=st.sampled_from(["pos", "vel", "tilt"]),
       axis=st.integers(0, 2), value=garbage, steps=st.integers(1, 5))
def test_a_vehicle_reporting_garbage_is_unhealthy_and_not_followed(vehicle, field, axis, value, steps):
    controller = make_controller(SCENARIO, SCENARIO.vehicles.spawn)
    pos = SCENARIO.vehicles.spawn + np.array([0.0, 0.0, 2.0])
    vel = np.zeros((N, 3))
    tilt = np.zeros(N)
    if field == "tilt":
        tilt[vehicle] = value
    else:
        {"pos": pos, "vel": vel}[field][vehicle, axis] = value
    state = sanitize(FleetState(t=0.0, pos=pos, vel=vel, tilt=tilt, healthy=np.ones(N, dtype=bool)))
    assert not state.healthy[vehicle]
    assert state.healthy.sum() == N - 1
    for k in range(steps):
        sp = controller.step(0.02 * (k + 1), state)
        # every setpoint sent is finite and stays near the formation: the garbage was not followed
        for a in (sp.pos, sp.vel, sp.acc):
            assert np.all(np.isfinite(a))
        assert np.all(np.linalg.norm(sp.pos - SCENARIO.vehicles.spawn, axis=1) < 5.0)

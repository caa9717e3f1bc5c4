"""CascadedController closed-loop behaviour on QuadFleet, measured on the vehicles' own state."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sim_vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from sim_vehicle.controller import CascadedController, ControllerGains, FlightLimits, SetpointBatch
from sim_vehicle.physics import QuadFleet, quat_from_euler

ALT = -10.0  # hover altitude, NED z


def hovering(n: int, airframe: Airframe = DEFAULT_AIRFRAME) -> tuple[QuadFleet, CascadedController]:
    """n vehicles settled in hover at ALT above their own origins."""
    fleet = QuadFleet(n, airframe)
    fleet.pos[:, 2] = ALT
    fleet.on_ground[:] = False
    fleet.motor[:] = airframe.hover_command
    ctrl = CascadedController(n, airframe)
    fly(fleet, ctrl, SetpointBatch.hold(fleet.pos.copy(), np.zeros(n)), 1.0)
    return fleet, ctrl


def fly(fleet, ctrl, sp, seconds, record=None):
    """Closed loop for `seconds`; record(fleet) is called after every step, results stacked."""
    out = []
    for _ in range(round(seconds / fleet.dt)):
        fleet.step(ctrl.update(fleet.t, fleet, sp))
        if record is not None:
            out.append(record(fleet))
    return np.array(out)


def step_metrics(t, y, y0, y1):
    """10-90 % rise time, overshoot in %, 2 % settling time of a step from y0 to y1."""
    s = (y - y0) / (y1 - y0)
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)]
    overshoot = max(0.0, s.max() - 1.0) * 100
    outside = np.nonzero(np.abs(s - 1) > 0.02)[0]
    settle = t[outside[-1] + 1] if outside.size else 0.0
    return rise, overshoot, settle


def test_hover_holds_within_5_cm_without_wind_after_takeoff_from_the_ground():
    fleet = QuadFleet(1)
    ctrl = CascadedController(1)
    target = np.array([[0.0, 0.0, -5.0]])
    fly(fleet, ctrl, SetpointBatch.hold(target, np.zeros(1)), 6.0)
    err = fly(fleet, ctrl, SetpointBatch.hold(target, np.zeros(1)), 10.0,
              record=lambda f: np.linalg.norm(f.pos[0] - target[0]))
    assert err.max() < 0.05
    # and it hovers on the airframe's hover thrust
    assert fleet.motor[0].mean() == pytest.approx(DEFAULT_AIRFRAME.hover_command, rel=0.01)


def test_2m_position_steps_meet_the_bounds_on_both_axes():
    # one fleet, four independent vehicles: north, east, up and down steps of 2 m
    fleet, ctrl = hovering(4)
    start = fleet.pos.copy()
    target = start + np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, -2.0], [0, 0, 2.0]])
    sp = SetpointBatch.hold(target, np.zeros(4))
    t0 = fleet.t
    hist = fly(fleet, ctrl, sp, 6.0, record=lambda f: np.concatenate([[f.t - t0], f.pos.ravel(), f.tilt()]))
    t, pos = hist[:, 0], hist[:, 1:13].reshape(-1, 4, 3)
    for i, axis in enumerate((0, 1, 2, 2)):
        rise, overshoot, settle = step_metrics(t, pos[:, i, axis], start[i, axis], target[i, axis])
        assert rise <= 1.2, (i, rise)
        assert overshoot <= 5.0, (i, overshoot)
        assert settle <= 2.5, (i, settle)
        others = [a for a in range(3) if a != axis]
        assert np.abs(pos[:, i, others] - start[i, others]).max() < 0.1  # little cross-coupling
    assert hist[:, 13:].max() < 0.35 + 0.05  # the tilt limit holds (small transient overshoot)


@pytest.mark.parametrize("rate_hz, stamped, bound_m", [
    (50, False, 0.05),  # stock PX4 semantics: the setpoint is held between updates
    (20, True, 0.03),  # stamped: carried forward along the feed-forward between updates
])
def test_position_with_velocity_and_acceleration_feed_forward_tracks_a_circle_at_4_mps(rate_hz, stamped, bound_m):
    fleet, ctrl = hovering(1)
    radius, speed, accel = 8.0, 4.0, 1.0  # centripetal 2 m/s^2; speed ramps up at 1 m/s^2
    centre = fleet.pos[0] - [radius, 0, 0]

    def ref(t):
        s, sd, sdd = (0.5 * accel * t * t, accel * t, accel) if t < speed / accel else \
            (0.5 * speed ** 2 / accel + speed * (t - speed / accel), speed, 0.0)
        c, si = np.cos(s / radius), np.sin(s / radius)
        return (centre + radius * np.array([c, si, 0]), sd * np.array([-si, c, 0]),
                sdd * np.array([-si, c, 0]) - sd * sd / radius * np.array([c, si, 0]))

    t0, err = fleet.t, []
    for k in range(round(16.0 / fleet.dt)):
        if k % (250 // rate_hz) == 0:  # setpoints stream at 20-50 Hz, as the coordinator sends them
            p, v, a = ref(fleet.t - t0)
            sp = SetpointBatch(pos=p[None], vel=v[None], acc=a[None], yaw=np.zeros(1), yaw_rate=np.full(1, np.nan),
                               stamp=np.array([fleet.t]) if stamped else None)
        fleet.step(ctrl.update(fleet.t, fleet, sp))
        err.append(np.linalg.norm(fleet.pos[0] - ref(fleet.t - t0)[0]))
    err = np.array(err)
    assert np.linalg.norm(fleet.vel[0]) == pytest.approx(speed, abs=0.05)
    assert err.max() < 0.08  # including the speed-up
    assert err[round(6.0 / fleet.dt):].max() < bound_m  # at 4 m/s on the circle


def test_position_with_velocity_feed_forward_tracks_a_3_mps_ramp():
    fleet, ctrl = hovering(1)
    start = fleet.pos[0].copy()
    nan = np.full((1, 3), np.nan)
    t0, err = fleet.t, []
    for k in range(round(8.0 / fleet.dt)):
        t = fleet.t - t0
        if k % 5 == 0:
            sp = SetpointBatch(pos=(start + [3.0 * t, 0, 0])[None], vel=np.array([[3.0, 0, 0]]), acc=nan,
                               yaw=np.zeros(1), yaw_rate=np.full(1, np.nan))
        fleet.step(ctrl.update(fleet.t, fleet, sp))
        err.append(abs(fleet.pos[0, 0] - (start[0] + 3.0 * (fleet.t - t0))))
    assert fleet.vel[0, 0] == pytest.approx(3.0, abs=0.02)
    assert np.max(err[round(4.0 / fleet.dt):]) < 0.05


def test_velocity_and_tilt_limits_are_per_vehicle():
    fleet, ctrl = hovering(3)
    ctrl.limits.xy_vel_max[1] = 2.0
    ctrl.limits.tilt_max[2] = 0.2
    nan = np.full((3, 3), np.nan)
    sp = SetpointBatch(pos=nan, vel=np.tile([30.0, 0.0, -10.0], (3, 1)), acc=nan, yaw=np.zeros(3),
                       yaw_rate=np.full(3, np.nan))
    hist = fly(fleet, ctrl, sp, 6.0, record=lambda f: np.concatenate([f.vel.ravel(), f.tilt()]))
    vel, tilt = hist[:, :9].reshape(-1, 3, 3), hist[:, 9:]
    assert vel[-1, 0, 0] == pytest.approx(12.0, abs=0.1)  # MPC_XY_VEL_MAX default
    assert vel[-1, 1, 0] == pytest.approx(2.0, abs=0.05)
    assert vel[:, :, 0].max() < 12.0 * 1.03
    np.testing.assert_allclose(vel[-1, :, 2], -3.0, atol=0.05)  # MPC_Z_VEL_MAX_UP
    assert tilt[:, 0].max() < 0.35 + 0.05
    assert tilt[:, 2].max() < 0.2 + 0.05
    assert tilt[:, 2].max() < tilt[:, 0].max() - 0.1
    sp_down = SetpointBatch(pos=nan, vel=np.tile([0.0, 0.0, 10.0], (3, 1)), acc=nan, yaw=np.zeros(3),
                            yaw_rate=np.full(3, np.nan))
    fly(fleet, ctrl, sp_down, 4.0)
    np.testing.assert_allclose(fleet.vel[:, 2], 1.5, atol=0.05)  # MPC_Z_VEL_MAX_DN


def test_vertical_thrust_keeps_priority_when_horizontal_demand_saturates():
    fleet, ctrl = hovering(1)
    sp = SetpointBatch.hold(fleet.pos + [60.0, 0, 0], np.zeros(1))
    z = fly(fleet, ctrl, sp, 8.0, record=lambda f: f.pos[0, 2])
    assert np.abs(z - ALT).max() < 0.25  # full-tilt acceleration to 12 m/s loses little height


def test_velocity_only_and_yaw_rate_setpoints():
    fleet, ctrl = hovering(1)
    nan = np.full((1, 3), np.nan)
    sp = SetpointBatch(pos=nan, vel=np.array([[1.0, -2.0, 0.5]]), acc=nan, yaw=np.full(1, np.nan),
                       yaw_rate=np.array([0.5]))
    fly(fleet, ctrl, sp, 4.0)
    np.testing.assert_allclose(fleet.vel[0], [1.0, -2.0, 0.5], atol=0.03)
    # yaw rate about world down; with the vehicle nearly level that is body z
    assert fleet.omega[0, 2] == pytest.approx(0.5, abs=0.02)
    # the exposed loop outputs: rate setpoint carries the feed-forward, and at constant velocity
    # the acceleration setpoint is just the drag being fed forward
    assert ctrl.rate_sp[0, 2] == pytest.approx(0.5, abs=0.02)
    drag_acc = np.array(DEFAULT_AIRFRAME.drag_coeff_n_s_per_m) / DEFAULT_AIRFRAME.mass_kg * [1.0, -2.0, 0.5]
    np.testing.assert_allclose(ctrl.acc_sp[0], drag_acc, atol=0.1)


def test_acceleration_only_setpoint_gives_that_acceleration():
    af = Airframe(drag_coeff_n_s_per_m=(0.0, 0.0, 0.0))  # so the commanded acceleration is all there is
    fleet, ctrl = hovering(1, af)
    nan = np.full((1, 3), np.nan)
    sp = SetpointBatch(pos=nan, vel=nan, acc=np.array([[1.5, -0.5, 0.0]]), yaw=np.zeros(1), yaw_rate=np.full(1, np.nan))
    fly(fleet, ctrl, sp, 0.5)  # attitude settles
    v0, t0 = fleet.vel[0].copy(), fleet.t
    fly(fleet, ctrl, sp, 2.0)
    np.testing.assert_allclose((fleet.vel[0] - v0) / (fleet.t - t0), [1.5, -0.5, 0.0], atol=0.05)


def test_yaw_setpoint_half_a_turn_away_is_reached_without_losing_position():
    fleet, ctrl = hovering(2)
    start = fleet.pos.copy()
    sp = SetpointBatch.hold(start, np.array([np.pi, -2.0]))
    drift = fly(fleet, ctrl, sp, 5.0, record=lambda f: np.linalg.norm(f.pos - start, axis=1))
    yaw = fleet.euler()[:, 2]
    assert abs(np.angle(np.exp(1j * (yaw[0] - np.pi)))) < 0.02
    assert yaw[1] == pytest.approx(-2.0, abs=0.02)
    assert drift.max() < 0.1


def test_vehicle_rows_are_independent():
    fleet2, ctrl2 = hovering(2)
    fleet1, ctrl1 = hovering(1)
    target = fleet1.pos + [2.0, -1.0, -1.0]
    crazy = SetpointBatch.hold(np.vstack([target, fleet2.pos[1] + [500.0, 300.0, -400.0]]), np.array([0.3, 3.0]))
    fly(fleet2, ctrl2, crazy, 3.0)
    fly(fleet1, ctrl1, SetpointBatch.hold(target, np.array([0.3])), 3.0)
    np.testing.assert_allclose(fleet2.pos[0], fleet1.pos[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fleet2.quat[0], fleet1.quat[0], rtol=0, atol=1e-9)


def test_reset_zeroes_only_the_masked_integrators():
    fleet, ctrl = hovering(2)
    fleet.wind_mean_ned[:] = [5.0, 0.0, 0.0]  # a steady push builds the velocity integrators
    fly(fleet, ctrl, SetpointBatch.hold(fleet.pos.copy(), np.zeros(2)), 3.0)
    assert np.all(np.abs(ctrl.vel_int[:, 0]) > 0.1)
    kept = ctrl.vel_int[1].copy()
    ctrl.reset(np.array([True, False]))
    np.testing.assert_array_equal(ctrl.vel_int[0], 0.0)
    np.testing.assert_array_equal(ctrl.rate_int[0], 0.0)
    np.testing.assert_array_equal(ctrl.vel_int[1], kept)
    with pytest.raises(ValueError, match="mask"):
        ctrl.reset(np.array([True]))


def test_a_sudden_5_mps_wind_is_trimmed_out_by_the_integrator():
    fleet, ctrl = hovering(1)
    fleet.wind_mean_ned[:] = [4.0, -3.0, 0.0]
    target = fleet.pos.copy()
    err = fly(fleet, ctrl, SetpointBatch.hold(target, np.zeros(1)), 9.0,
              record=lambda f: np.linalg.norm(f.pos[0] - target[0]))
    assert err.max() < 0.06
    assert err[round(6.0 / fleet.dt):].max() < 0.02


def test_motor_commands_stay_in_range_and_finite_after_a_motor_failure():
    fleet, ctrl = hovering(2)
    fleet.motor_health[0, 2] = 0.0
    cmds = fly(fleet, ctrl, SetpointBatch.hold(fleet.pos + [3.0, 0, 0], np.zeros(2)), 3.0,
               record=lambda f: ctrl.update(f.t, f, SetpointBatch.hold(f.pos, np.zeros(2))))
    assert np.all((cmds >= 0) & (cmds <= 1))
    assert np.all(np.isfinite(fleet.pos)) and np.all(np.isfinite(fleet.quat))
    assert fleet.pos[0, 2] > ALT + 1.0  # a quad that lost a rotor comes down ...
    assert abs(fleet.pos[1, 0] - 3.0) < 0.05  # ... and the healthy one is not affected


def test_recovers_from_a_tumble_and_returns_to_its_position():
    fleet, ctrl = hovering(3)
    start = fleet.pos.copy()
    fleet.quat[:] = quat_from_euler(np.array([1.0, 2.5, 3.1]), np.zeros(3), np.zeros(3))  # up to upside down
    fleet.omega[:] = [5.0, 0.0, 2.0]
    fly(fleet, ctrl, SetpointBatch.hold(start, np.zeros(3)), 6.0)
    np.testing.assert_allclose(fleet.pos, start, atol=0.05)
    assert fleet.tilt().max() < 0.01


def test_empty_setpoint_brakes_to_a_stop():
    fleet, ctrl = hovering(1)
    fleet.vel[0] = [3.0, -2.0, 1.0]
    fly(fleet, ctrl, SetpointBatch.empty(1), 4.0)
    np.testing.assert_allclose(fleet.vel[0], 0.0, atol=0.02)


@pytest.mark.parametrize("build, match", [
    (lambda: SetpointBatch(pos=np.zeros((2, 3)), vel=np.zeros((2, 3)), acc=np.zeros((1, 3)), yaw=np.zeros(2),
                           yaw_rate=np.zeros(2)), "acc must have shape"),
    (lambda: SetpointBatch(pos=np.zeros((2, 3)), vel=np.full((2, 3), np.inf), acc=np.zeros((2, 3)),
                           yaw=np.zeros(2), yaw_rate=np.zeros(2)), "SetpointBatch.vel has an entry that is inf"),
    (lambda: SetpointBatch.hold(np.array([[1e300, 0.0, -5.0]]), 0.0), "SetpointBatch.pos has an entry"),
    (lambda: SetpointBatch(pos=np.zeros((2, 3)), vel=np.zeros((2, 3)), acc=np.zeros((2, 3)), yaw=np.zeros(2),
                           yaw_rate=np.zeros(2), stamp=np.zeros(3)), "SetpointBatch.stamp"),
    (lambda: SetpointBatch(pos=np.zeros(3), vel=np.zeros(3), acc=np.zeros(3), yaw=np.zeros(1),
                           yaw_rate=np.zeros(1)), "pos must have shape"),
    (lambda: ControllerGains(pos_p_xy=-1.0), "pos_p_xy"),
    (lambda: ControllerGains(att_p=(1.0, float("nan"), 1.0)), "att_p"),
    (lambda: ControllerGains(thrust_min=0.9, thrust_max=0.5), "thrust_min"),
    (lambda: CascadedController(0), "n"),
    (lambda: CascadedController(2, limits=FlightLimits.default(3)), "xy_vel_max must have shape"),
])
def test_bad_input_is_rejected_with_a_clear_error(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_bad_limits_and_mismatched_sizes_are_rejected_at_update():
    fleet, ctrl = hovering(2)
    ctrl.limits.tilt_max = np.array([0.3, np.nan])
    with pytest.raises(ValueError, match="tilt_max"):
        ctrl.update(fleet.t, fleet, SetpointBatch.empty(2))
    ctrl.limits = FlightLimits.default(2)
    with pytest.raises(ValueError, match="setpoint n=3"):
        ctrl.update(fleet.t, fleet, SetpointBatch.empty(3))


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(euler=arrays(float, (3, 3), elements=st.floats(-3.1, 3.1, **finite)),
       omega=arrays(float, (3, 3), elements=st.floats(-20, 20, **finite)),
       vel=arrays(float, (3, 3), elements=st.floats(-30, 30, **finite)),
       target=arrays(float, (3, 3), elements=st.floats(-1e5, 1e5, **finite)),
       given_mask=arrays(bool, (3, 3, 3)),
       yaw=arrays(float, 3, elements=st.floats(-10, 10, **finite)))
def test_any_state_and_setpoint_gives_bounded_finite_motor_commands(euler, omega, vel, target, given_mask, yaw):
    fleet = QuadFleet(3)
    fleet.pos[:, 2] = ALT
    fleet.on_ground[:] = False
    fleet.quat[:] = quat_from_euler(euler[:, 0], euler[:, 1], euler[:, 2])
    fleet.omega[:] = omega
    fleet.vel[:] = vel
    ctrl = CascadedController(3)
    # each of pos / vel / acc given or not per entry: every PX4 type_mask combination
    pos, v_sp, a_sp = (np.where(given_mask[k], target / (1, 100, 1000)[k], np.nan) for k in range(3))
    sp = SetpointBatch(pos=pos, vel=v_sp, acc=a_sp, yaw=yaw, yaw_rate=np.full(3, np.nan))
    for _ in range(20):
        cmd = ctrl.update(fleet.t, fleet, sp)
        assert cmd.shape == (3, 4)
        assert np.all(np.isfinite(cmd)) and np.all((cmd >= 0) & (cmd <= 1))
        fleet.step(cmd)
    assert np.all(np.isfinite(fleet.pos)) and np.all(np.isfinite(ctrl.vel_int)) and np.all(np.isfinite(ctrl.rate_int))

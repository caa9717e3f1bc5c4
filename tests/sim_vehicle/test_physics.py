"""QuadFleet against closed-form results: hover, free fall, drag, motor lag, ground, wind."""
from __future__ import annotations

import numpy as np
import pytest

from contracts.constants import GRAVITY_MPS2
from sim_vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from sim_vehicle.physics import QuadFleet, Wind, quat_from_euler, quat_to_euler, quat_to_rotmat

G = GRAVITY_MPS2
NO_DRAG = Airframe(drag_coeff_n_s_per_m=(0.0, 0.0, 0.0))


def airborne(n: int = 1, airframe: Airframe = DEFAULT_AIRFRAME, z: float = -100.0, **kw) -> QuadFleet:
    fleet = QuadFleet(n, airframe, **kw)
    fleet.pos[:, 2] = z
    fleet.on_ground[:] = False
    return fleet


def run(fleet: QuadFleet, cmd: np.ndarray, seconds: float) -> None:
    cmd = np.broadcast_to(cmd, (fleet.n, 4))
    for _ in range(round(seconds / fleet.dt)):
        fleet.step(cmd)


def test_default_airframe_hovers_near_half_throttle():
    af = DEFAULT_AIRFRAME
    assert af.mass_kg == pytest.approx(1.5)
    assert 0.45 <= af.hover_command <= 0.55
    # four equal rotors at the hover command carry exactly the weight
    assert 4 * af.hover_command * af.max_thrust_per_motor_n == pytest.approx(af.mass_kg * G)


def test_hover_command_holds_position_and_attitude():
    fleet = airborne(z=-10.0)
    fleet.motor[:] = DEFAULT_AIRFRAME.hover_command
    run(fleet, DEFAULT_AIRFRAME.hover_command, 10.0)
    assert np.allclose(fleet.pos, [[0, 0, -10.0]], atol=1e-9)
    assert np.allclose(fleet.vel, 0.0, atol=1e-9)
    assert np.allclose(fleet.thrust_n().sum(), DEFAULT_AIRFRAME.mass_kg * G)
    assert np.allclose(fleet.specific_force(), [[0, 0, -G]])  # accelerometer reads 1 g up
    assert fleet.tilt()[0] == pytest.approx(0.0, abs=1e-12)


def test_free_fall_without_drag_is_g_t_squared_over_two():
    fleet = airborne(airframe=NO_DRAG)
    run(fleet, 0.0, 2.0)
    t = fleet.t
    assert t == pytest.approx(2.0)
    # semi-implicit Euler is O(dt): its error here is g t dt / 2 = 0.04 m
    assert fleet.pos[0, 2] - (-100.0) == pytest.approx(0.5 * G * t ** 2, abs=0.05)
    assert fleet.vel[0, 2] == pytest.approx(G * t, rel=1e-9)
    assert not fleet.on_ground[0]


def test_free_fall_with_linear_drag_matches_closed_form_early_and_terminal_velocity():
    af = DEFAULT_AIRFRAME
    fz = af.drag_coeff_n_s_per_m[2]
    tau = af.mass_kg / fz
    v_t = af.mass_kg * G / fz
    fleet = airborne(z=-5000.0)
    run(fleet, 0.0, 0.3)
    # before drag matters the fall is g t^2 / 2 (drag changes it by f t^3 g / (6 m) = 0.7 cm)
    assert fleet.pos[0, 2] + 5000.0 == pytest.approx(0.5 * G * 0.3 ** 2, abs=0.02)
    run(fleet, 0.0, 2.7)
    t = fleet.t
    z_exact = v_t * (t - tau * (1 - np.exp(-t / tau)))
    assert fleet.pos[0, 2] + 5000.0 == pytest.approx(z_exact, rel=2e-3)
    assert fleet.vel[0, 2] == pytest.approx(v_t * (1 - np.exp(-t / tau)), rel=2e-3)
    run(fleet, 0.0, 12 * tau - t)
    assert fleet.vel[0, 2] == pytest.approx(v_t, rel=1e-4)  # v_t = m g / f_z


def test_motor_lag_is_first_order_with_the_airframe_time_constant():
    af = DEFAULT_AIRFRAME
    fleet = airborne()
    tau = af.motor_time_constant_s
    run(fleet, 1.0, tau)
    assert fleet.motor[0] == pytest.approx(np.full(4, 1 - np.exp(-1.0)), rel=1e-9)
    run(fleet, 1.0, 4 * tau)
    assert fleet.motor[0] == pytest.approx(np.full(4, 1 - np.exp(-5.0)), rel=1e-9)


def test_commands_are_clipped_and_nan_means_motor_off():
    fleet = airborne()
    fleet.step(np.array([[2.0, -1.0, np.nan, np.inf]]))
    lag = 1 - np.exp(-fleet.dt / DEFAULT_AIRFRAME.motor_time_constant_s)
    assert fleet.motor[0] == pytest.approx([lag, 0.0, 0.0, lag])
    with pytest.raises(ValueError, match=r"motor_cmd must have shape \(1, 4\)"):
        fleet.step(np.zeros((2, 4)))


@pytest.mark.parametrize("rotors, axis, sign", [
    ((0, 3), 0, -1),  # right-side rotors (1 front-right, 4 rear-right) lift the right side: roll left
    ((0, 2), 1, +1),  # front rotors (1, 3): nose up, positive pitch in FRD
    ((0, 1), 2, +1),  # CCW rotors (1, 2): their drag torque yaws the body clockwise, positive in FRD
])
def test_differential_thrust_turns_the_body_the_px4_quad_x_way(rotors, axis, sign):
    af = DEFAULT_AIRFRAME
    cmd = np.full((1, 4), af.hover_command)
    cmd[0, list(rotors)] += 0.05
    fleet = airborne()
    fleet.motor[:] = cmd
    run(fleet, cmd, 0.1)
    others = [i for i in range(3) if i != axis]
    assert np.sign(fleet.omega[0, axis]) == sign
    assert np.allclose(fleet.omega[0, others], 0.0, atol=1e-9)
    # closed form for the torque about the turned axis, from the allocation matrix
    thrust = cmd[0] * af.max_thrust_per_motor_n
    torque = (af.allocation @ thrust)[1 + axis]
    assert fleet.omega[0, axis] == pytest.approx(torque / af.inertia_kgm2[axis] * fleet.t, rel=1e-6)


def test_vectorised_fleet_of_five_equals_five_single_runs():
    rng = np.random.default_rng(7)
    cmds = rng.uniform(0.4, 0.6, size=(400, 5, 4))
    start = rng.uniform(-3, 3, size=(5, 3)) + [0, 0, -50.0]
    fleet = airborne(5)
    fleet.pos[:] = start
    for c in cmds:
        fleet.step(c)
    for i in range(5):
        single = airborne(1)
        single.pos[:] = start[i]
        for c in cmds:
            single.step(c[i:i + 1])
        np.testing.assert_allclose(single.pos[0], fleet.pos[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(single.vel[0], fleet.vel[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(single.quat[0], fleet.quat[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(single.omega[0], fleet.omega[i], rtol=0, atol=1e-12)


def test_a_vehicles_gusts_do_not_depend_on_the_fleet_size():
    wind = Wind(mean_ned_mps=(1.0, -2.0, 0.3), gust_std_mps=1.5)
    hover = np.full(4, DEFAULT_AIRFRAME.hover_command)
    big, small, calm = airborne(5, wind=wind, seed=3), airborne(2, wind=wind, seed=3), airborne(2)
    for _ in range(400):
        for f in (big, small, calm):
            f.step(np.tile(hover, (f.n, 1)))
    np.testing.assert_allclose(small.pos, big.pos[:2], rtol=0, atol=1e-12)
    assert not np.allclose(small.pos, calm.pos, atol=0.1)  # the wind was really there


def test_disarmed_vehicle_sits_on_the_ground_without_sinking_or_sliding():
    fleet = QuadFleet(2)
    fleet.pos[1, :2] = [5.0, -3.0]
    run(fleet, 0.0, 5.0)
    assert np.all(fleet.on_ground)
    np.testing.assert_array_equal(fleet.pos, [[0, 0, 0], [5.0, -3.0, 0]])
    np.testing.assert_array_equal(fleet.vel, 0.0)
    # spinning up below the weight does not lift it either, even with a crosswind
    windy = QuadFleet(1, wind=Wind(mean_ned_mps=(8.0, 0.0, 0.0)))
    run(windy, 0.8 * DEFAULT_AIRFRAME.hover_command, 3.0)
    np.testing.assert_array_equal(windy.pos, 0.0)
    assert windy.on_ground[0]


def test_lift_off_above_the_weight_and_touchdown_without_sinking():
    fleet = QuadFleet(1)
    run(fleet, 1.1 * DEFAULT_AIRFRAME.hover_command, 2.0)
    assert fleet.pos[0, 2] < -0.5 and not fleet.on_ground[0]
    fleet.vel[0, :2] = [3.0, 1.0]  # land while moving sideways
    run(fleet, 0.0, 3.0)
    assert fleet.on_ground[0]
    assert fleet.pos[0, 2] == 0.0
    x_landed = fleet.pos[0, :2].copy()
    run(fleet, 0.0, 1.0)
    np.testing.assert_array_equal(fleet.pos[0, :2], x_landed)  # no sliding after touchdown
    assert fleet.tilt()[0] == pytest.approx(0.0, abs=1e-12)


def test_drag_acts_on_air_relative_velocity():
    wind = (4.0, -2.0, 0.0)
    fleet = airborne(wind=Wind(mean_ned_mps=wind), z=-10.0)
    hover = DEFAULT_AIRFRAME.hover_command
    fleet.motor[:] = hover
    tau = DEFAULT_AIRFRAME.mass_kg / DEFAULT_AIRFRAME.drag_coeff_n_s_per_m[0]
    run(fleet, hover, 2.0)
    # level at hover thrust: horizontal velocity relaxes exponentially towards the wind
    np.testing.assert_allclose(fleet.vel[0, :2], np.array(wind[:2]) * (1 - np.exp(-fleet.t / tau)), rtol=1e-2)
    assert fleet.pos[0, 2] == pytest.approx(-10.0, abs=1e-9)


def test_gusts_are_seeded_deterministic_with_the_requested_spread():
    wind = Wind(gust_std_mps=2.0, gust_time_constant_s=0.5)
    a, b, c = (airborne(400, wind=wind, seed=s) for s in (11, 11, 12))
    for _ in range(1000):  # 4 s = 8 correlation times: stationary
        for f in (a, b, c):
            f.step(np.zeros((400, 4)))
    np.testing.assert_array_equal(a.gust_ned, b.gust_ned)
    assert not np.allclose(a.gust_ned, c.gust_ned)
    # 1200 independent samples (vehicles x axes): the spread is within a few per cent of 2 m/s
    assert np.std(a.gust_ned) == pytest.approx(2.0, rel=0.08)
    assert np.abs(np.mean(a.gust_ned)) < 0.2
    np.testing.assert_allclose(a.air_velocity_ned, a.gust_ned)  # no mean wind given


def test_an_airframe_spread_changes_each_vehicles_mass_drag_and_thrust():
    """At the nominal hover command, level: a vehicle 10 % heavier sinks at g (1 - 1/1.1), one with
    10 % weaker rotors at g (1 - 0.9), the nominal one holds; in a wind, each one's horizontal
    velocity relaxes with its own m / c. The factors are seeded per vehicle, within the fraction."""
    from sim_vehicle.physics import airframe_spread
    g = 9.80665
    hover = DEFAULT_AIRFRAME.hover_command
    wind = (4.0, 0.0, 0.0)
    spread = np.array([[1.0, 1.0, 1.0], [1.1, 1.0, 1.0], [1.0, 1.0, 0.9], [1.0, 2.0, 1.0]])
    fleet = airborne(4, wind=Wind(mean_ned_mps=wind), z=-50.0, spread=spread)
    fleet.motor[:] = hover
    run(fleet, hover, 1.0)
    t, mass, c = fleet.t, DEFAULT_AIRFRAME.mass_kg * spread[:, 0], np.asarray(DEFAULT_AIRFRAME.drag_coeff_n_s_per_m)
    # sinking from rest against the vertical drag: v = a0 tau (1 - exp(-t / tau)), tau = m / c_z
    a0 = np.array([0.0, g * (1 - 1 / 1.1), g * 0.1, 0.0])
    tau_z = mass / (c[2] * spread[:, 1])
    np.testing.assert_allclose(fleet.vel[:, 2], a0 * tau_z * (1 - np.exp(-t / tau_z)), rtol=2e-3, atol=1e-9)
    tau = mass / (c[0] * spread[:, 1])
    np.testing.assert_allclose(fleet.vel[:, 0], wind[0] * (1 - np.exp(-t / tau)), rtol=1e-2)
    f = airframe_spread(7, np.arange(200), 0.1)
    assert f.shape == (200, 3) and np.all((f >= 0.9) & (f <= 1.1)) and f.std() > 0.05
    np.testing.assert_array_equal(airframe_spread(7, np.arange(5, 10), 0.1), f[5:10])   # by vehicle index
    assert not np.allclose(airframe_spread(8, np.arange(200), 0.1), f)


def test_a_gust_field_is_one_over_space_correlated_over_its_length():
    """gust_length_m = L: 150 pairs of vehicles spread over 100 L, each pair d apart. The gusts'
    correlation across pairs is exp(-d^2 / 2 L^2) (Gaussian covariance; 64 Fourier modes: within
    ~0.15), their spread the requested std; the same seed and origins give the same field in
    another process (QuadFleet), a vehicle's gust is read where it is."""
    L, std = 10.0, 1.5
    wind = Wind(gust_std_mps=std, gust_time_constant_s=0.5, gust_length_m=L)
    rng = np.random.default_rng(3)
    centres = rng.uniform(-50 * L, 50 * L, (150, 3))
    direction = rng.normal(size=(150, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)

    def gusts(d, seed=5):
        origin = np.vstack([centres, centres + d * direction])
        fleet = airborne(300, wind=wind, seed=seed, origin_ned=origin)
        for _ in range(250):   # 1 s = 2 correlation times: 98 % of the stationary variance
            fleet.step(np.zeros((300, 4)))
        return fleet.gust_ned[:150], fleet.gust_ned[150:]

    for d in (0.0, 0.3 * L, L, 3 * L):
        a, b = gusts(d)
        corr = np.corrcoef(a.ravel(), b.ravel())[0, 1]
        assert corr == pytest.approx(np.exp(-d * d / (2 * L * L)), abs=0.15), d
    assert np.std(a) == pytest.approx(std, rel=0.25)
    np.testing.assert_array_equal(gusts(3 * L)[0], a)               # seeded
    assert not np.allclose(gusts(3 * L, seed=6)[0], a)


def test_euler_and_quaternion_conversions_round_trip():
    rng = np.random.default_rng(1)
    euler = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3.1, 3.1, 200)])
    q = quat_from_euler(euler[:, 0], euler[:, 1], euler[:, 2])
    np.testing.assert_allclose(quat_to_euler(q), euler, atol=1e-9)
    rot = quat_to_rotmat(q)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    fleet = QuadFleet(200)
    fleet.quat[:] = q
    np.testing.assert_allclose(fleet.euler(), euler, atol=1e-9)
    body_z = quat_to_rotmat(q)[:, :, 2]
    np.testing.assert_allclose(np.cos(fleet.tilt()), body_z[:, 2], atol=1e-12)


@pytest.mark.parametrize("kwargs, field", [
    (dict(mass_kg=-1.0), "mass_kg"),
    (dict(inertia_kgm2=(0.1, 0.1)), "inertia_kgm2"),
    (dict(inertia_kgm2=(0.1, 0.0, 0.1)), "inertia_kgm2"),
    (dict(drag_coeff_n_s_per_m=(0.1, -0.1, 0.1)), "drag_coeff_n_s_per_m"),
    (dict(motor_time_constant_s=float("nan")), "motor_time_constant_s"),
    (dict(max_thrust_per_motor_n=3.0), "max_thrust_per_motor_n"),
])
def test_bad_airframe_is_rejected_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Airframe(**kwargs)


@pytest.mark.parametrize("build, field", [
    (lambda: QuadFleet(0), "n"),
    (lambda: QuadFleet(2, dt=0.0), "dt"),
    (lambda: QuadFleet(2, seed=-1), "seed"),
    (lambda: Wind(mean_ned_mps=(1.0, float("inf"), 0.0)), "mean_ned_mps"),
    (lambda: Wind(gust_std_mps=-1.0), "gust_std_mps"),
    (lambda: Wind(gust_time_constant_s=0.0), "gust_time_constant_s"),
])
def test_bad_fleet_and_wind_arguments_are_rejected_naming_the_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()

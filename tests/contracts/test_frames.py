import numpy as np
import pytest

from contracts import frames


def test_enu_ned_axes():
    # 1 m east, 2 m north, 3 m up  ->  2 m north, 1 m east, 3 m down (z negative)
    np.testing.assert_allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])


def test_enu_ned_round_trip_vectorised():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3))
    out = frames.enu_to_ned(v)
    assert out.shape == (100, 3)
    np.testing.assert_allclose(frames.ned_to_enu(out), v)


@pytest.mark.parametrize("yaw_enu, yaw_ned", [(0.0, np.pi / 2), (np.pi / 2, 0.0), (np.pi, -np.pi / 2)])
def test_yaw_conversion(yaw_enu, yaw_ned):
    # facing east is ENU yaw 0 and NED yaw +90 deg; facing north is ENU 90 deg and NED 0
    assert frames.yaw_enu_to_ned(yaw_enu) == pytest.approx(yaw_ned)
    assert frames.yaw_ned_to_enu(yaw_ned) == pytest.approx(np.mod(yaw_enu + np.pi, 2 * np.pi) - np.pi)


def test_geodetic_round_trip_and_scale():
    ref = (47.397742, 8.545594, 488.0)  # PX4 SITL default home
    ned = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, -10.0], [0.0, 100.0, 5.0], [-250.0, 300.0, -30.0]])
    lla = frames.ned_offset_to_geodetic(*ref, ned)
    np.testing.assert_allclose(lla[0], ref)
    # 100 m north is 100 / (R * pi/180) degrees of latitude
    assert lla[1, 0] - ref[0] == pytest.approx(100.0 / (frames.EARTH_RADIUS_M * np.pi / 180), rel=1e-6)
    assert lla[1, 2] == pytest.approx(498.0)
    np.testing.assert_allclose(frames.geodetic_to_ned_offset(*ref, lla), ned, atol=1e-6)

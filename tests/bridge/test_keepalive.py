"""Keepalive setpoints are carried along their feed-forward, so a stalled ground station does not pull
its vehicles back (closed-form cases)."""
import math

import pytest

from bridge.link import KEEPALIVE_CARRY_MAX_S, _carried, _Setpoint

NAN3 = (math.nan,) * 3


def test_carried_setpoint_moves_along_its_feed_forward():
    sp = _Setpoint(mask=0, pos=(1.0, 2.0, -5.0), vel=(2.0, 0.0, -1.0), acc=(0.0, 1.0, 0.0), yaw=0.3)
    c = _carried(sp, 0.2)
    # p + (v + a t / 2) t and v + a t
    assert c.pos == pytest.approx((1.4, 2.02, -5.2))
    assert c.vel == pytest.approx((2.0, 0.2, -1.0))
    assert c.acc == sp.acc and c.yaw == sp.yaw and c.mask == sp.mask


def test_carry_stops_at_its_limit_and_holds():
    sp = _Setpoint(mask=0, pos=(0.0, 0.0, -5.0), vel=(4.0, 0.0, 0.0), acc=NAN3)
    held = _carried(sp, 10.0)
    assert held.pos == pytest.approx((4.0 * KEEPALIVE_CARRY_MAX_S, 0.0, -5.0))
    assert held.vel == (0.0, 0.0, 0.0)
    assert all(math.isnan(a) for a in held.acc)   # not given stays not given


def test_setpoints_without_position_or_velocity_are_resent_as_they_are():
    vel_only = _Setpoint(mask=0, vel=(1.0, 0.0, 0.0))
    pos_only = _Setpoint(mask=0, pos=(1.0, 0.0, -2.0))
    assert _carried(vel_only, 0.3) is vel_only
    assert _carried(pos_only, 0.3) is pos_only

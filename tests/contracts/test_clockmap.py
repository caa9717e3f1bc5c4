"""Mission time <-> a vehicle's clock, with re-anchoring skips (closed form)."""
import numpy as np
import pytest

from contracts.clockmap import ClockMap


def test_without_skips_the_clock_is_the_start_clock_plus_mission_time():
    c = ClockMap(250.0)
    t = np.array([0.0, 0.02, 7.5])
    assert np.allclose(c.clock(t), 250.0 + t) and np.allclose(c.mission(250.0 + t), t)
    assert c.offset_s == 0.0


def test_skips_move_the_clock_on_from_their_instant_and_invert_exactly():
    c = ClockMap(10.0)
    c.skip(2.0, 0.5)       # from mission t = 2 the vehicle is 0.5 s further on its clock
    c.skip(3.0, 0.25)
    assert c.steps == [(2.0, 0.5), (3.0, 0.75)] and c.offset_s == 0.75
    t = np.array([0.0, 1.99, 2.0, 2.5, 3.0, 4.0])
    assert np.allclose(c.clock(t), 10.0 + t + [0, 0, 0.5, 0.5, 0.75, 0.75])
    assert np.allclose(c.mission(c.clock(t)), t)
    # clock values a skip jumped over (12.0 .. 12.5) belong to the skip's instant
    assert np.allclose(c.mission([12.0, 12.2, 12.49]), 2.0)
    assert c.as_list() == [[2.0, 0.5], [3.0, 0.75]]


def test_a_clock_map_never_skips_backwards():
    with pytest.raises(ValueError, match="only skips forward"):
        ClockMap(0.0).skip(1.0, -0.1)

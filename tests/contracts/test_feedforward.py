"""contracts.feedforward.carry: closed-form cases, its cap, and floats and arrays alike."""
import math

import numpy as np
import pytest

from contracts.feedforward import carry


def test_position_and_velocity_move_along_the_feed_forward():
    pos, vel = carry(np.array([1.0, 2.0, -5.0]), np.array([2.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]), 0.2, 0.5)
    assert pos == pytest.approx([1.4, 2.02, -5.2])        # p + (v + a t / 2) t
    assert vel == pytest.approx([2.0, 0.2, -1.0])         # v + a t


def test_the_age_is_capped_by_the_caller():
    pos, vel = carry(0.0, 4.0, 1.0, 10.0, 0.25)
    assert pos == pytest.approx(4.0 * 0.25 + 0.5 * 0.25 ** 2) and vel == pytest.approx(4.25)


@pytest.mark.parametrize("age", [0.0, -0.3, math.nan])
def test_no_age_leaves_the_setpoint_as_it_is(age):
    pos, vel = carry(np.array([1.0, -2.0, 3.0]), np.array([-1.0, 2.0, 0.5]), np.ones(3), age, 0.5)
    assert pos.tolist() == [1.0, -2.0, 3.0] and vel.tolist() == [-1.0, 2.0, 0.5]


def test_floats_per_axis_give_what_arrays_give():
    p, v, a = np.array([0.3, -1.0, 2.0]), np.array([1.5, -0.2, 0.0]), np.array([0.4, 0.0, -2.0])
    pos, vel = carry(p, v, a, 0.37, 0.5)
    for k in range(3):
        pk, vk = carry(float(p[k]), float(v[k]), float(a[k]), 0.37, 0.5)
        assert pk == pos[k] and vk == vel[k]              # bit for bit: the same expression

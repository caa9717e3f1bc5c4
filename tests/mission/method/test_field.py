"""3D-APF: -grad U, repulsion to the surface, vertical field, stall detection and vortex escape."""
from __future__ import annotations

import numpy as np
import pytest

from mission.config.types import FieldParams, ObstacleSpec
from mission.method.field import Field
from mission.method.obstacles import Obstacles

ELLIPSOID = ObstacleSpec("ellipsoid", (15.0, 15.0, 0.0), (5.0, 5.0, 30.0))


def field(params: FieldParams, *specs: ObstacleSpec, n: int = 1) -> Field:
    return Field(params, Obstacles.from_specs(specs), n)


@pytest.mark.parametrize("m, k", [(2.0, 2.0), (1.5, 3.0)])
def test_attractive_is_minus_grad_of_the_potential(m, k):
    p = FieldParams(eps=1.3, kp=0.5, m=m, k=k)
    f = field(p)
    goal = np.array([[30.0, 30.0, 30.0]])
    q = np.array([[3.0, 7.0, 2.0]])

    def u(x):
        e = x - goal[0]
        return 0.5 * p.eps * (np.hypot(e[0], e[1]) ** m + p.kp * abs(e[2]) ** k)
    h = 1e-6
    grad = np.array([(u(q[0] + h * np.eye(3)[i]) - u(q[0] - h * np.eye(3)[i])) / (2 * h) for i in range(3)])
    np.testing.assert_allclose(f.attractive(q, goal)[0], -grad, rtol=1e-6)
    np.testing.assert_allclose(f.attractive(goal, goal), 0.0)


def test_repulsion_uses_distance_to_the_cross_section_surface():
    p = FieldParams(eta=0.8, ko=2.0, d_l=10.0)
    f = field(p, ELLIPSOID)
    z = 15.0
    r = 5.0 * np.sqrt(1 - (z / 30.0) ** 2)
    q = np.array([[15.0 - r - 1.0, 15.0, z], [15.0 - r - 12.0, 15.0, z]])
    rep, rho, _ = f.repulsive(q, 0.0)
    np.testing.assert_allclose(rho[:, 0], [1.0, 12.0])
    mag = p.eta * (p.ko / 1.0 - p.ko / p.d_l) * p.ko / 1.0 ** 2
    np.testing.assert_allclose(rep[0], [-mag, 0.0, 0.0])               # away from the obstacle, horizontal
    np.testing.assert_allclose(rep[1], 0.0)                            # beyond D_L


def test_inside_push_is_outward_and_grows_with_depth():
    f = field(FieldParams(eta=0.8, inside_gain=50.0), ELLIPSOID)
    q = np.array([[16.0, 15.0, 5.0], [19.0, 15.0, 5.0]])                # deep and just inside
    rep, rho, _ = f.repulsive(q, 0.0)
    assert np.all(rho[:, 0] < 0)
    assert np.all(rep[:, 0] > 0) and rep[0, 0] > rep[1, 0]


def test_vertical_field_near_ahead_below_top_only():
    p = FieldParams(vertical_gain=2.0, vertical_margin_m=2.0, d_l=10.0)
    f = field(p, ELLIPSOID, n=5)
    goals = np.tile([30.0, 30.0, 30.0], (5, 1))
    q = np.array([[8.0, 8.0, 10.0],       # ahead, within D_L of the footprint
                  [8.0, 8.0, 31.0],       # between top and top + margin: partial
                  [8.0, 8.0, 33.0],       # above top + margin
                  [0.0, 0.0, 10.0],       # 16 m from the footprint: beyond D_L
                  [22.0, 22.0, 10.0]])    # obstacle behind (passed)
    fz = f.vertical(q, goals, 0.0)[:, 2]
    assert fz[0] > 0.5 and 0 < fz[1] < fz[0]
    np.testing.assert_allclose(fz[2:], 0.0)
    assert f.vertical(q[:1], goals[:1], 0.0)[0, :2].tolist() == [0.0, 0.0]


def test_repulsion_above_top_fades_out():
    f = field(FieldParams(eta=100.0, vertical_margin_m=2.0), ELLIPSOID, n=3)
    q = np.array([[21.0, 15.0, 29.9], [21.0, 15.0, 30.5], [21.0, 15.0, 31.5]])
    rep = np.linalg.norm(f.repulsive(q, 0.0)[0], axis=1)
    assert rep[0] > rep[1] > 0 and rep[2] == 0.0


TALL = ObstacleSpec("cylinder", (20.0, 0.0, 0.0), (2.0, 2.0, 40.0))
STALL = FieldParams(eta=100.0, vortex_gain=3.0, stall_speed_mps=0.3, stall_time_s=1.0)


def stalled_drone(params: FieldParams) -> tuple[Field, np.ndarray, np.ndarray]:
    """A drone on the line to its goal, held where the repulsion balances the attraction."""
    f = field(params, TALL)
    goal = np.array([[40.0, 0.0, 10.0]])
    q = np.array([[15.5, 0.0, 10.0]])
    return f, q, goal


def test_stall_on_the_line_triggers_a_deterministic_vortex():
    signs = []
    for _ in range(2):
        f, q, goal = stalled_drone(STALL)
        v = np.zeros((1, 3))
        fg, fa = f.force(q, v, goal, 0.0, 0.01, np.array([0]))
        assert fa[0, 1] == 0.0                                        # symmetric: no sideways push yet
        for k in range(150):
            fg, fa = f.force(q, v, goal, 0.01 * k, 0.01, np.array([0]))
        signs.append(int(f.vortex[0]))
        assert abs(fa[0, 1]) > 0.1                                     # the escape is tangential
        # +1: pass on the right of the travel direction (east-bound: south, -y)
        assert np.sign(fa[0, 1]) == -1
    assert signs == [1, 1]


def test_no_vortex_when_moving_or_near_goal():
    f, q, goal = stalled_drone(STALL)
    v = np.array([[1.0, 0.0, 0.0]])
    q = q - [5.0, 0.0, 0.0]                                         # closing in at 1 m/s: progress
    for k in range(300):
        f.force(q + v * 0.01 * k, v, goal, 0.01 * k, 0.01, np.array([0]))
    assert f.vortex[0] == 0
    f2 = field(STALL, TALL)
    for k in range(300):
        f2.force(np.array([[15.5, 0.0, 10.0]]), np.zeros((1, 3)), np.array([[16.5, 0.0, 10.0]]), 0.01 * k, 0.01,
                 np.array([0]))
    assert f2.vortex[0] == 0


def test_vortex_direction_follows_the_obstacle_offset():
    f = field(STALL, ObstacleSpec("cylinder", (20.0, 1.0, 0.0), (2.0, 2.0, 40.0)))   # left of the line
    q, goal = np.array([[15.5, 0.0, 10.0]]), np.array([[40.0, 0.0, 10.0]])
    assert f._direction(q, goal, 0.0, np.array([0]))[0] == 1           # so pass on the right
    f_r = field(STALL, ObstacleSpec("cylinder", (20.0, -1.0, 0.0), (2.0, 2.0, 40.0)))
    assert f_r._direction(q, goal, 0.0, np.array([0]))[0] == -1        # right of the line: pass left


def test_vectorised_shapes():
    f = field(FieldParams(vertical_gain=2.0, vortex_gain=1.0), ELLIPSOID, TALL, n=50)
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 30, (50, 3))
    fg, fa = f.force(q, rng.normal(size=(50, 3)), q + 5.0, 0.0, 0.01, np.arange(50))
    assert fg.shape == fa.shape == (50, 3) and np.all(np.isfinite(fg)) and np.all(np.isfinite(fa))

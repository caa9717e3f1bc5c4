"""mission.method.kernels: the summation orders they reproduce, and closed-form results."""
import numpy as np

from mission.method import kernels
from mission.method.reference import close_pairs, remove_rotation


def test_pairwise_sum_is_numpys_sum_bit_for_bit():
    rng = np.random.default_rng(0)
    for n in list(range(0, 40)) + [127, 128, 129, 300, 1001]:
        a = rng.normal(size=n) * 10.0 ** rng.integers(-3, 4, size=n)
        assert kernels.pairwise_sum(a) == a.sum(), n


def test_fma_rounds_once():
    # (1 + 2^-30)^2 - 1 - 2^-29 = 2^-60: lost by a separate product, kept by a fused one
    x = 1.0 + 2.0 ** -30
    c = -(1.0 + 2.0 ** -29)

    from numba import njit

    @njit
    def fused(a, b, c):
        return kernels._fma(a, b, c)
    assert x * x + c == 0.0
    assert fused(x, x, c) == 2.0 ** -60


def test_close_pairs_are_all_pairs_in_triu_order():
    rng = np.random.default_rng(1)
    for n in (2, 5, 48, 49, 300):
        q = rng.uniform(0.0, 0.4 * n ** (1 / 3) * 2.0, size=(n, 3))
        pairs, diff, dist = close_pairs(q, 1.0)
        i, j = np.triu_indices(n, k=1)
        d = np.linalg.norm(q[i] - q[j], axis=1)
        near = d < 1.0
        assert pairs.tolist() == np.stack([i[near], j[near]], axis=1).tolist()
        np.testing.assert_array_equal(diff, q[i[near]] - q[j[near]])
        np.testing.assert_allclose(dist, d[near], rtol=1e-15)


def test_remove_rotation_removes_a_rigid_rotation_and_keeps_a_translation():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(7, 3)) * 4.0
    r = q - q.mean(axis=0)
    alpha = np.array([0.3, -0.2, 0.5])
    shift = np.array([1.0, 2.0, -0.5])
    a = np.cross(alpha, r) + shift
    np.testing.assert_allclose(remove_rotation(q, a), np.broadcast_to(shift, a.shape), atol=1e-12)
    # collinear points: the inertia tensor is singular, nothing is removed
    line = np.outer(np.arange(4.0), [1.0, 2.0, 0.0])
    acc = rng.normal(size=(4, 3))
    np.testing.assert_array_equal(remove_rotation(line, acc), acc)

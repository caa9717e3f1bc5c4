"""Constraint dynamics: Jacobian, stability at dt = 0.01 (paper and stiff gains), energy."""
from __future__ import annotations

import numpy as np
import pytest

from mission.method.dynamics import ConstraintDynamics
from mission.method.formation import all_pairs_edges, auto_rigid_edges, desired_distances, slot_offsets

DT = 0.01


def triangle(ks: float, kd: float) -> tuple[ConstraintDynamics, np.ndarray]:
    off = slot_offsets("triangle", 3, 4.0)
    e = all_pairs_edges(3)
    return ConstraintDynamics(3, e, desired_distances(off, e), ks, kd), off


def kicked(off: np.ndarray) -> np.ndarray:
    return off + np.array([[0.3, -0.2, 0.1], [-0.1, 0.25, -0.2], [0.05, 0.0, 0.3]])


def explicit_euler(dyn: ConstraintDynamics, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The naive integrator: qdd = -J^T (Ks rho + Kd J v), explicit in everything."""
    a = dyn.constraint_force(q, v)
    return q + DT * v, v + DT * a


def test_jacobian_matches_finite_differences_and_has_six_nonzeros_per_row():
    dyn, off = triangle(10.0, 5.0)
    q = kicked(off)
    j = dyn.jacobian(q)
    assert j.shape == (3, 9) and np.all(np.diff(j.indptr) == 6)
    h = 1e-6
    num = np.zeros((3, 9))
    for k in range(9):
        dq = np.zeros(9)
        dq[k] = h
        num[:, k] = (dyn.residual(q + dq.reshape(3, 3)) - dyn.residual(q - dq.reshape(3, 3))) / (2 * h)
    np.testing.assert_allclose(j.toarray(), num, atol=1e-6)


def test_explicit_euler_diverges_with_paper_gains_implicit_is_stable():
    dyn, off = triangle(10.0, 5.0)
    q_e, v_e = kicked(off), np.zeros((3, 3))
    with np.errstate(all="ignore"):                      # it overflows: that is the point
        for _ in range(20):                              # 0.2 s
            q_e, v_e = explicit_euler(dyn, q_e, v_e)
        assert not np.all(np.isfinite(q_e)) or np.max(np.abs(dyn.residual(q_e))) > 1e3
    q, v = kicked(off), np.zeros((3, 3))
    for _ in range(500):
        q, v = dyn.step(q, v, np.zeros((3, 3)), DT)
    assert np.max(np.abs(dyn.residual(q))) < 1e-3
    assert np.max(np.abs(v)) < 1e-3


@pytest.mark.parametrize("ks, kd", [(10.0, 5.0), (1000.0, 100.0), (1e5, 0.0)])
def test_energy_non_increasing_without_external_forces(ks, kd):
    dyn, off = triangle(ks, kd)
    q = kicked(off)
    v = np.array([[1.0, 0.0, 0.5], [0.0, -1.0, 0.0], [0.3, 0.3, -0.3]])
    energy = [dyn.energy(q, v)]
    for _ in range(300):
        q, v = dyn.step(q, v, np.zeros((3, 3)), DT)
        energy.append(dyn.energy(q, v))
    assert np.all(np.diff(energy) <= 1e-9 * max(energy[0], 1.0))
    assert np.all(np.isfinite(q))


def test_momentum_conserved_internal_forces():
    dyn, off = triangle(1000.0, 100.0)
    q, v = kicked(off), np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 0.0]])
    p0 = v.sum(axis=0)
    for _ in range(100):
        q, v = dyn.step(q, v, np.zeros((3, 3)), DT)
    np.testing.assert_allclose(v.sum(axis=0), p0, atol=1e-9)


def test_split_step_separates_correction_and_external_response():
    off = slot_offsets("grid", 9, 4.0)
    e = auto_rigid_edges(off)
    dyn = ConstraintDynamics(9, e, desired_distances(off, e), 1000.0, 100.0)
    f = np.tile([1.0, -2.0, 0.5], (9, 1))
    a_corr, a_ext = dyn.split_step(off, np.zeros((9, 3)), f, DT)
    np.testing.assert_allclose(a_corr, 0.0, atol=1e-12)              # in shape, at rest: nothing to correct
    np.testing.assert_allclose(a_ext, f, atol=1e-9)                  # a uniform push is a rigid translation


def test_sparse_and_dense_solves_agree():
    off = slot_offsets("grid", 60, 4.0)                              # 180 dof: sparse path
    e = auto_rigid_edges(off)
    d = desired_distances(off, e)
    rng = np.random.default_rng(3)
    q, v, f = off + 0.2 * rng.standard_normal(off.shape), rng.standard_normal(off.shape), rng.standard_normal(off.shape)
    sparse = ConstraintDynamics(60, e, d, 1000.0, 100.0)
    assert not sparse._dense
    _, v_new = sparse.step(q, v, f, DT)
    j = sparse.jacobian(q).toarray()
    a = np.eye(180) + (DT * 100.0 + DT * DT * 1000.0) * j.T @ j
    rhs = v.ravel() + DT * (f.ravel() - 1000.0 * (j.T @ sparse.residual(q)))
    np.testing.assert_allclose(v_new, np.linalg.solve(a, rhs).reshape(-1, 3), atol=1e-10)


def test_bad_gains_rejected():
    with pytest.raises(ValueError, match="ks"):
        ConstraintDynamics(3, all_pairs_edges(3), np.ones(3), -1.0, 1.0)
    with pytest.raises(ValueError, match="desired distances"):
        ConstraintDynamics(3, all_pairs_edges(3), np.ones(2), 1.0, 1.0)

"""Constraint dynamics of the reference formation (method.md), unit mass per drone (M = I).

    rho_e = |q_i - q_j|^2 - d_e^2,   J = d rho / d q  (E, 3N), 6 nonzeros per row
    lambda = Ks rho + Kd J qdot,     qdd = f - c qdot - J^T lambda

The constraint modes are stiff (rate ~ d^2 Ks: ~1500 1/s for the paper's triangle at Ks = 10,
Kd = 5), so explicit integrators blow up at dt = 0.01. We integrate linearly-implicitly
(backward Euler on velocity, with rho linearised at the new velocity,
rho(q+) ~ rho + dt J v+):

    [(1 + dt c) I + (dt Kd + dt^2 Ks) J^T J] v+ = v + dt (f - Ks J^T rho),   q+ = q + dt v+

The matrix is symmetric positive definite for any gains and dt, so the step is unconditionally
stable; it damps the stiff modes (numerical dissipation), which keeps the Lyapunov candidate
V = 0.5 |qdot|^2 + 0.5 Ks |rho|^2 non-increasing without external forces.

Solve: Cholesky, as the matrix is symmetric positive definite: dense for small fleets (LAPACK
potrf); otherwise sparse and supernodal (mission.method.kernels.sparse_cholesky), the vehicles
eliminated in minimum-degree order of the edge graph. The ordering, the factor's structure and
where each matrix entry lands in it depend only on the graph, so they are worked out once per
formation (`_sparse_structure`), and each step only refills and refactors the numbers. Both are
direct: the step is exact to rounding, every step. (The banded LAPACK Cholesky before it, in
reverse Cuthill-McKee order, cost 5.9 ms a factorisation for the 1000-drone grid: the few long
edges of auto_rigid_edges widen the band to 192, ~110 Mflop; minimum degree fills ~14 Mflop.)
The matrix and right-hand sides are assembled by a compiled kernel
(mission.method.kernels.constraint_system, no scipy.sparse or numpy dispatch).
"""
from __future__ import annotations

import heapq

import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dpotrf, dpotrs

from mission.method import kernels

DENSE_MAX_DOF = 150       # 3N up to this: dense Cholesky (LAPACK's, faster at this size)


def _block_ids(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row/column ids of the (E, 3, 3) blocks at (a, b), flattened in [edge, row, col] order."""
    return np.repeat(a, 3, axis=1).ravel(), np.tile(b, (1, 3)).ravel()


class ConstraintDynamics:
    def __init__(self, n: int, edges: np.ndarray, desired: np.ndarray, ks: float, kd: float,
                 drag: float = 0.0):
        edges = np.asarray(edges, dtype=int).reshape(-1, 2)
        desired = np.asarray(desired, dtype=float).reshape(-1)
        if desired.shape[0] != edges.shape[0]:
            raise ValueError(f"desired distances: need {edges.shape[0]}, got {desired.shape[0]}")
        for name, val in (("ks", ks), ("kd", kd), ("drag", drag)):
            if not np.isfinite(val) or val < 0:
                raise ValueError(f"constraint dynamics {name} must be finite and >= 0, got {val!r}")
        self.n, self.edges, self.desired = n, edges, desired
        self.ks, self.kd, self.drag = float(ks), float(kd), float(drag)
        e = edges.shape[0]
        dof = 3 * n
        i3 = 3 * edges[:, :1] + np.arange(3)                          # (E, 3) columns of vehicle i
        j3 = 3 * edges[:, 1:] + np.arange(3)
        # J with a fixed pattern; only .data changes
        self._j_indices = np.concatenate([i3, j3], axis=1).ravel()
        self._j_indptr = np.arange(0, 6 * e + 1, 6)
        # A = a I + b J^T J: COO entries (diagonal, then per edge the 4 blocks of u u^T), summed in
        # this order into the dense matrix or the sparse factor (kernels.constraint_system, entry k at
        # flat index _target[k], skipped where < 0)
        blocks = [_block_ids(i3, i3), _block_ids(j3, j3), _block_ids(i3, j3), _block_ids(j3, i3)]
        rows = np.concatenate([np.arange(dof)] + [r for r, _ in blocks])
        cols = np.concatenate([np.arange(dof)] + [c for _, c in blocks])
        self._dense = dof <= DENSE_MAX_DOF
        if self._dense:
            self._target = rows * dof + cols
            self._size = dof * dof
            # incidence matrix (N, E) so that J^T x = D @ (u * x)
            self._incidence = np.zeros((n, e))
            self._incidence[edges[:, 0], np.arange(e)] = 1.0
            self._incidence[edges[:, 1], np.arange(e)] = -1.0
        else:
            order, self._factor, find = _sparse_structure(n, edges)
            self._perm = (3 * order[:, None] + np.arange(3)).ravel()    # factor's dof k is dof _perm[k]
            renum = np.empty(dof, dtype=np.int64)
            renum[self._perm] = np.arange(dof)
            r, c = renum[rows], renum[cols]
            self._target = np.where(r >= c, find(r, c), -1)     # the lower triangle
            self._size = int(self._factor[3][-1])
            self._incidence = np.zeros((0, e))       # (J^T x summed per edge in the kernel)
        self._target = self._target.astype(np.int64)
        self._edges64 = edges.astype(np.int64)

    # ---- constraint quantities ---------------------------------------------------------------
    def residual(self, q: np.ndarray) -> np.ndarray:
        """(E,) rho_e = |q_i - q_j|^2 - d_e^2."""
        return self._residual(q[self.edges[:, 0]] - q[self.edges[:, 1]])

    def _residual(self, diff: np.ndarray) -> np.ndarray:
        """residual from the edge vectors q_i - q_j (E, 3)."""
        return (diff * diff).sum(axis=1) - self.desired ** 2

    def jacobian(self, q: np.ndarray) -> sp.csr_matrix:
        """Sparse (E, 3N) d rho / d q: 2 (q_i - q_j) at i, -2 (q_i - q_j) at j."""
        u = 2.0 * (q[self.edges[:, 0]] - q[self.edges[:, 1]])
        data = np.concatenate([u, -u], axis=1).ravel()
        return sp.csr_matrix((data, self._j_indices, self._j_indptr), shape=(self.edges.shape[0], 3 * self.n))

    def energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """Lyapunov candidate without the field: 0.5 |v|^2 + 0.5 Ks |rho|^2."""
        rho = self.residual(q)
        return float(0.5 * (v ** 2).sum() + 0.5 * self.ks * (rho ** 2).sum())

    def constraint_force(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N, 3) explicit constraint force -J^T (Ks rho + Kd J v) (for diagnostics and tests)."""
        j = self.jacobian(q)
        lam = self.ks * self.residual(q) + self.kd * (j @ v.ravel())
        return -(j.T @ lam).reshape(-1, 3)

    # ---- integration -------------------------------------------------------------------------
    def _sparse_solve(self, flat: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """(1 + K, 3N) right-hand sides -> their solutions, the same shape."""
        info = kernels.sparse_cholesky(flat, *self._factor)
        if info:
            raise np.linalg.LinAlgError(f"constraint system not positive definite (column {info})")
        return kernels.sparse_solve(flat, *self._factor[:6], self._perm, rhs)

    def split_step(self, q: np.ndarray, v: np.ndarray, f_ext: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The step's acceleration (v+ - v) / dt in two parts, both (N, 3), by linearity:

        a_corr = (A^-1 (v - dt Ks J^T rho) - v) / dt   constraint correction (spring + damping)
        a_ext  = A^-1 f                                 the constraint-consistent response to f
        so a caller can scale the response to external forces (limits) without weakening the
        constraint correction. f_ext may be (N, 3) or a stack (K, N, 3) of separate forces (a_ext
        then (K, N, 3)); one factorisation, 1 + K right-hand sides.
        """
        f_ext = np.asarray(f_ext, dtype=float)
        if self.edges.shape[0] == 0:
            a_ext = f_ext / (1.0 + dt * self.drag)
            return -self.drag * v / (1.0 + dt * self.drag), a_ext
        q = np.ascontiguousarray(q, dtype=float)
        v = np.ascontiguousarray(v, dtype=float)
        forces = np.ascontiguousarray(f_ext.reshape(-1, self.n, 3))
        flat, rhs = kernels.constraint_system(q, v, forces, self._edges64, np.ascontiguousarray(self.desired, dtype=float),
                                              self._incidence, self._target, self._size, self.ks, self.kd,
                                              self.drag, float(dt))
        if self._dense:
            # LAPACK directly (what scipy's cho_factor / cho_solve call, without their checks);
            # the matrix is symmetric, so its transpose is the Fortran-ordered one without a copy
            dof = 3 * self.n
            chol, info = dpotrf(flat.reshape(dof, dof).T, lower=0, overwrite_a=1, clean=0)
            if info:
                raise np.linalg.LinAlgError(f"constraint system not positive definite (potrf info {info})")
            sol = dpotrs(chol, rhs.T, lower=0)[0].T          # (its solutions are Fortran-ordered)
        else:
            sol = self._sparse_solve(flat, rhs)
        return (sol[0].reshape(-1, 3) - v) / dt, (sol[1:] / dt).reshape(f_ext.shape)

    def step(self, q: np.ndarray, v: np.ndarray, f_ext: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One linearly-implicit step (module docstring): returns (q+, v+), both (N, 3)."""
        a_corr, a_ext = self.split_step(q, v, f_ext, dt)
        v_new = v + dt * (a_corr + a_ext)
        return q + dt * v_new, v_new


def _sparse_structure(n: int, edges: np.ndarray):
    """The symbolic Cholesky of A's graph (the edge graph, 3 x 3 blocks per vehicle): (order,
    factor, find). order (N,): vehicles in minimum-degree elimination order (ties to the lower
    index, so deterministic). factor: the arrays kernels.sparse_cholesky takes, for fundamental
    supernodes (runs of vehicles whose factor columns share one structure). find(r, c): the
    flat index of entry (r, c), r >= c, of the reordered matrix in that storage."""
    adj = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    heap = [(len(adj[v]), v) for v in range(n)]
    heapq.heapify(heap)
    alive = np.ones(n, bool)
    order, below = [], []
    while heap:
        deg, v = heapq.heappop(heap)
        if not alive[v] or deg != len(adj[v]):
            continue                          # eliminated, or a stale degree
        alive[v] = False
        nb = adj[v]
        order.append(v)
        below.append(nb)                      # the factor column's structure (as vehicles)
        for a in nb:
            adj[a] |= nb
            adj[a] -= {a, v}
            heapq.heappush(heap, (len(adj[a]), a))
    order = np.array(order, dtype=np.int64)
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    struct = [sorted(int(rank[x]) for x in nb) for nb in below]
    # fundamental supernodes: vehicle k + 1 joins k's when k's structure is k + 1 and k + 1's
    first = [0] + [k for k in range(1, n) if struct[k - 1] != [k] + struct[k]]
    last = first[1:] + [n]
    veh_rows = [list(range(a, b)) + struct[b - 1] for a, b in zip(first, last)]
    sn_of = np.repeat(np.arange(len(first)), np.diff(first + [n]))
    col0 = 3 * np.array(first, dtype=np.int64)
    width = 3 * (np.array(last) - np.array(first)).astype(np.int64)
    length = 3 * np.array([len(r) for r in veh_rows], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(width * length)]).astype(np.int64)
    rows = np.concatenate([(3 * np.array(r)[:, None] + np.arange(3)).ravel() for r in veh_rows]).astype(np.int64)
    rows_ptr = np.concatenate([[0], np.cumsum(length)]).astype(np.int64)
    # a row's position in its supernode: search the (supernode, row) keys, sorted as stored
    dof = 3 * n
    keys = np.repeat(np.arange(len(first)), length) * dof + rows

    def position(s, r):
        return np.searchsorted(keys, s * dof + r) - rows_ptr[s]

    def find(r, c):
        s = sn_of[c // 3]
        return off[s] + (c - col0[s]) * length[s] + position(s, r)

    # updates: supernode d's rows below its own columns, in runs by the supernode they fall in
    upd = []
    for d in range(len(first)):
        below_rows = rows[rows_ptr[d] + width[d]:rows_ptr[d + 1]]
        if below_rows.size == 0:
            continue
        owner = sn_of[below_rows // 3]
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        ends = np.r_[starts[1:], owner.size]
        for a, b in zip(starts, ends):
            upd.append((int(owner[a]), d, int(width[d] + a), int(width[d] + b)))
    upd.sort()
    upd_s = np.array([u[0] for u in upd], dtype=np.int64)
    upd_ptr = np.searchsorted(upd_s, np.arange(len(first) + 1)).astype(np.int64)
    upd_d = np.array([u[1] for u in upd], dtype=np.int64)
    upd_p = np.array([u[2] for u in upd], dtype=np.int64)
    upd_q = np.array([u[3] for u in upd], dtype=np.int64)
    rel_parts = [position(s, rows[rows_ptr[d] + p:rows_ptr[d + 1]]) for s, d, p, _ in upd]
    upd_rel = np.concatenate([[0], np.cumsum([x.size for x in rel_parts])])[:-1].astype(np.int64)
    rel = (np.concatenate(rel_parts) if rel_parts else np.zeros(0)).astype(np.int64)
    factor = (col0, width, length, off, rows, rows_ptr, upd_ptr, upd_d, upd_p, upd_q, upd_rel, rel)
    return order, factor, find

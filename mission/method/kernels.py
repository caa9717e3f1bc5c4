"""Compiled (numba) per-vehicle math of the coordinator's sub-step: field (with the obstacle
queries), separation, leash, limits, rate limit, integration and separation enforcement, and the
assembly of the constraint system.

Why compiled: for 3-100 vehicles a sub-step was ~300 small numpy calls (field, obstacles, limits,
constraint assembly), 2.1-2.4 ms a coordinator step for 3-10 drones and ~11 ms for 100 on a
2-core test machine: interpreter and dispatch overhead, not arithmetic. Loops over vehicles (and
obstacles, pairs, edges) with scalar arithmetic compiled by numba do the same arithmetic in
microseconds, as the simulator's kernels do (sim_vehicle/kernels.py). `cache=True` keeps the
machine code beside this file, so only the first process after an install pays the compile.

The callers stay in field.py, obstacles.py, reference.py, dynamics.py and coordinator.py, which
document the formulas; the kernels evaluate them operation for operation in the same order
(numpy's sums over 3 or 2 columns, its sequential reductions over rows, the pairwise summation
numpy uses for a whole-array sum), because the trajectories are rounding-sensitive and pinned to a
recording (tests/mission/method/test_coordinator_equivalence.py). The module constants those files
define are passed in as arguments (this module imports none of them: no import cycle, and no
constant frozen into a cached kernel behind its definition's back). fastmath stays off;
error_model="numpy" gives IEEE results (inf / NaN) where numpy's np.where evaluated a branch it
then discarded. Small fleets' constraint solve stays in scipy's LAPACK wrappers; large fleets'
is the sparse Cholesky here (sparse_cholesky, sparse_solve; see dynamics.py): a different
summation order than the band it replaced, so its runs agree to rounding, not bit for bit.
"""
from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_JIT = dict(cache=True, error_model="numpy")


# ---- small helpers ---------------------------------------------------------------------------
@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (llvm.fma): what OpenBLAS's kernels compute for a matrix product."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64")
        return builder.call(fn, args)
    return sig, codegen


@njit(cache=True, inline="always")
def _nmin(a, b):
    """np.minimum for two floats (NaN propagates)."""
    return a if (a < b or a != a) else b


@njit(cache=True, inline="always")
def _clip01_nan0(x):
    """np.minimum(np.fmax(x, 0.0), 1.0): NaN to 0, +inf to 1."""
    if x != x:
        return 0.0
    return min(max(x, 0.0), 1.0)


@njit(cache=True, inline="always")
def _norm3(x, y, z):
    return math.sqrt(x * x + y * y + z * z)


@njit(**_JIT)
def pairwise_sum(a):
    """numpy's pairwise summation of a contiguous 1-D array (what ndarray.sum() computes)."""
    n = a.shape[0]
    if n < 8:
        res = 0.0 if n == 0 else a[0]   # (-0.0 kept as numpy keeps it)
        for i in range(1, n):
            res += a[i]
        return res
    if n <= 128:
        r = np.empty(8)
        for j in range(8):
            r[j] = a[j]
        m = n - n % 8
        for i in range(8, m, 8):
            for j in range(8):
                r[j] += a[i + j]
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for i in range(m, n):
            res += a[i]
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a[:n2]) + pairwise_sum(a[n2:])


# ---- obstacles -------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _ellipse(d0, d1, a0, a1):
    """(rho, n0, n1): first-order planar distance to an ellipse outline and its outward normal."""
    x = d0 / a0
    y = d1 / a1
    r = math.sqrt(x * x + y * y)
    g0 = d0 / (a0 * a0)
    g1 = d1 / (a1 * a1)
    gn = math.sqrt(g0 * g0 + g1 * g1)
    if gn > 1e-12:
        return (r - 1.0) * r / gn, g0 / gn, g1 / gn
    return -min(a0, a1), 1.0, 0.0


@njit(cache=True, inline="always")
def _section(dz, h, hemi, cyl):
    """(scale of the semi-axes, exists) of a cross-section dz above the centre (height h):
    the full ellipse for an ellipsoid; constant for a cylinder and below a hemisphere's base."""
    x = dz / h
    frac = 1.0 - x * x
    if cyl or (hemi and dz < 0):
        frac = 1.0
    ex = frac > 0     # (for a hemisphere this implies dz < h)
    if cyl:
        ex = dz >= 0 and dz <= h
    return math.sqrt(max(frac, 0.0)), ex     # frac <= 1


@njit(**_JIT)
def cross_section(z, c, radii, hemi, cyl):
    """Obstacles.cross_section: semi-axes (P, O, 2) at altitudes z (P,), and exists (P, O)."""
    n, m = z.shape[0], c.shape[0]
    axes = np.empty((n, m, 2))
    exists = np.empty((n, m), dtype=np.bool_)
    for i in range(n):
        for k in range(m):
            s, ex = _section(z[i] - c[k, 2], radii[k, 2], hemi[k], cyl[k])
            axes[i, k, 0], axes[i, k, 1] = radii[k, 0] * s, radii[k, 1] * s
            exists[i, k] = ex
    return axes, exists


@njit(**_JIT)
def planar(p, c, radii, hemi, cyl, rim):
    """Obstacles.planar for points p (P, 3), centres c (O, 3): rho, normal, exists,
    footprint_rho, footprint_normal, above."""
    n, m = p.shape[0], c.shape[0]
    rho = np.empty((n, m))
    normal = np.empty((n, m, 2))
    exists = np.empty((n, m), dtype=np.bool_)
    fp_rho = np.empty((n, m))
    fp_normal = np.empty((n, m, 2))
    above = np.empty((n, m))
    for i in range(n):
        pz = p[i, 2]
        for k in range(m):
            s, ex = _section(pz - c[k, 2], radii[k, 2], hemi[k], cyl[k])
            a0 = a1 = 1.0
            if ex:
                a0, a1 = radii[k, 0] * s, radii[k, 1] * s
            d0 = p[i, 0] - c[k, 0]
            d1 = p[i, 1] - c[k, 1]
            fr, f0, f1 = _ellipse(d0, d1, radii[k, 0], radii[k, 1])
            ab = pz - (c[k, 2] + radii[k, 2])
            # the cross-section's outline only where it is used (not above the top of a missing
            # section), and the footprint's where they are the same ellipse (a cylinder, s = 1)
            if ex or not ab > 0:
                if a0 == radii[k, 0] and a1 == radii[k, 1]:
                    r, n0, n1 = fr, f0, f1
                else:
                    r, n0, n1 = _ellipse(d0, d1, a0, a1)
            if ab > 0:
                pt = math.sqrt(d0 * d0 + d1 * d1)
                pm = max(pt, 1e-12)
                n0, n1 = d0 / pm, d1 / pm
                if not ex:
                    r = math.hypot(max(pt - rim[k], 0.0), ab)
            elif not ex:
                r = np.inf
            rho[i, k] = r
            normal[i, k, 0], normal[i, k, 1] = n0, n1
            exists[i, k] = ex
            fp_rho[i, k] = fr
            fp_normal[i, k, 0], fp_normal[i, k, 1] = f0, f1
            above[i, k] = ab
    return rho, normal, exists, fp_rho, fp_normal, above


# ---- field -----------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _power(x, e):
    """x ** e as numpy's array ** scalar computes it (its fast paths for these exponents)."""
    if e == 2.0:
        return x * x
    if e == 1.0:
        return x
    if e == 0.0:
        return 1.0
    if e == 0.5:
        return math.sqrt(x)
    if e == -1.0:
        return 1.0 / x
    return x ** e


@njit(**_JIT)
def attractive(q, goals, linear, gain, c_xy, c_z, m, k):
    """Field.attractive: e * gain when linear (m = k = 2), else the general power law."""
    n = q.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        e0, e1, e2 = q[i, 0] - goals[i, 0], q[i, 1] - goals[i, 1], q[i, 2] - goals[i, 2]
        if linear:
            out[i, 0], out[i, 1], out[i, 2] = e0 * gain[0], e1 * gain[1], e2 * gain[2]
            continue
        rxy = math.sqrt(e0 * e0 + e1 * e1)
        rz = abs(e2)
        wxy = _power(max(rxy, 1e-9), m - 2.0) if rxy > 1e-9 else (0.0 if m > 2 else 1.0)
        wz = _power(max(rz, 1e-9), k - 2.0) if rz > 1e-9 else (0.0 if k > 2 else 1.0)
        cxy = c_xy * wxy
        cz = c_z * wz
        out[i, 0], out[i, 1], out[i, 2] = -(cxy * e0), -(cxy * e1), -(cz * e2)
    return out


@njit(**_JIT)
def repulsion(rho, normal, above, eta, ko, d_l, inside_gain, fade, rho_min):
    """Field._repulsion: (N, 2) horizontal repulsion from a planar query."""
    n, m = rho.shape
    out = np.zeros((n, 2))
    ko_dl = ko / d_l
    for i in range(n):
        for k in range(m):
            r = rho[i, k]
            rc = max(r, rho_min)
            mag = eta * (ko / rc - ko_dl) * ko / (rc * rc) if r < d_l else 0.0
            if r <= 0.0:
                mag = mag + inside_gain * -min(r, 0.0)
            mag = mag * max(1.0 - max(above[i, k], 0.0) / fade, 0.0)
            out[i, 0] += mag * normal[i, k, 0]
            out[i, 1] += mag * normal[i, k, 1]
    return out


@njit(**_JIT)
def unit_to_goal(q, goals):
    """_unit_to_goal: (N, 2) horizontal unit directions from q to the goals (0 at a goal)."""
    n = q.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        g0, g1 = goals[i, 0] - q[i, 0], goals[i, 1] - q[i, 1]
        s = max(math.sqrt(g0 * g0 + g1 * g1), 1e-9)
        out[i, 0], out[i, 1] = g0 / s, g1 / s
    return out


@njit(**_JIT)
def climb(z, fp_rho, fp_normal, top, u, d_l, margin, gain):
    """Field._climb: (N,) vertical field from a planar query and the unit directions to the goals."""
    n, m = fp_rho.shape
    out = np.empty(n)
    for i in range(n):
        best = -np.inf
        for k in range(m):
            w_h = min(max(1.0 - fp_rho[i, k] / d_l, 0.0), 1.0)
            w_h = w_h * w_h
            w_v = min(max((top[k] + margin - z[i]) / margin, 0.0), 1.0)
            w_a = min(max(-(u[i, 0] * fp_normal[i, k, 0] + u[i, 1] * fp_normal[i, k, 1]), 0.0), 1.0)
            w = w_h * w_v * w_a
            if w > best:
                best = w
        out[i] = gain * best
    return out


@njit(**_JIT)
def vortex_direction(q, goals, c, obs_idx):
    """Field._direction: vortex sign per obstacle in obs_idx (centres c), +1 = counter-clockwise
    normal rotation = pass on the right: on the side away from the obstacle centre relative to
    the centroid -> goal line."""
    n = q.shape[0]
    cx, cy, gx, gy = q[0, 0], q[0, 1], goals[0, 0], goals[0, 1]
    for i in range(1, n):
        cx += q[i, 0]
        cy += q[i, 1]
        gx += goals[i, 0]
        gy += goals[i, 1]
    cx, cy = cx / n, cy / n
    ux, uy = gx / n - cx, gy / n - cy
    out = np.empty(obs_idx.shape[0], np.int64)
    for p in range(obs_idx.shape[0]):
        wx, wy = c[obs_idx[p], 0] - cx, c[obs_idx[p], 1] - cy
        out[p] = 1 if ux * wy - uy * wx >= 0.0 else -1      # >= 0: obstacle left of the line
    return out


@njit(**_JIT)
def field_force(q, v, goals, dt, idx, att, obs, prm, stall_time, best_dist, v_avg, vortex):
    """Field.force (see there): (f_att, f) for the active rows; updates the stall state and
    vortex (full-index arrays) in place.

    att = (linear, gain (3,), c_xy, c_z, m, k); obs = (centres (O, 3), radii, hemi, cyl, rim);
    prm = (eta, ko, d_l, inside_gain, fade, vertical_margin, vertical_gain, vortex_gain,
    stall_speed, stall_time_s, rho_min, stall_goal_dist, stall_cos).
    """
    linear, gain, c_xy, c_z, m_exp, k_exp = att
    c, radii, hemi, cyl, rim = obs
    (eta, ko, d_l, inside_gain, fade, margin, vertical_gain, vortex_gain, stall_speed, stall_time_s,
     rho_min, stall_goal_dist, stall_cos) = prm
    n = q.shape[0]
    n_obs = c.shape[0]
    f_att = attractive(q, goals, linear, gain, c_xy, c_z, m_exp, k_exp)
    f = np.zeros((n, 3))
    if n_obs == 0:
        return f_att, f
    rho, normal, _, fp_rho, fp_normal, above = planar(q, c, radii, hemi, cyl, rim)
    r_xy = repulsion(rho, normal, above, eta, ko, d_l, inside_gain, fade, rho_min)
    f[:, :2] = r_xy
    u = unit_to_goal(q, goals)
    if vertical_gain != 0.0:
        top = np.empty(n_obs)
        for k in range(n_obs):
            top[k] = c[k, 2] + radii[k, 2]
        f[:, 2] = climb(q[:, 2], fp_rho, fp_normal, top, u, d_l, margin, vertical_gain)
    if vortex_gain == 0.0:
        return f_att, f
    # stall detection (Field.force's comments)
    gain_min = stall_speed * stall_time_s
    v_avg_gain = min(dt / max(stall_time_s, dt), 1.0)
    any_stalled = False
    stalled = np.empty(n, dtype=np.bool_)
    dist = np.empty(n)
    for i in range(n):
        j = idx[i]
        d = _norm3(q[i, 0] - goals[i, 0], q[i, 1] - goals[i, 1], q[i, 2] - goals[i, 2])
        dist[i] = d
        best = best_dist[j]
        gained = d < best - gain_min
        best_dist[j] = d if gained else best
        st = 0.0 if gained else stall_time[j] + dt
        stall_time[j] = st
        for a in range(3):
            va = v_avg[j, a]
            v_avg[j, a] = va + (v[i, a] - va) * v_avg_gain
        stalled[i] = st >= stall_time_s
        any_stalled |= stalled[i]
    if any_stalled:
        new = np.zeros(n_obs, dtype=np.bool_)
        any_new = False
        for i in range(n):
            if not stalled[i]:
                continue
            a0, a1 = f_att[i, 0], f_att[i, 1]
            r0, r1 = r_xy[i, 0], r_xy[i, 1]
            opposing = (a0 * r0 + a1 * r1) < stall_cos * math.sqrt(a0 * a0 + a1 * a1) * math.sqrt(r0 * r0 + r1 * r1)
            slow = _norm3(v_avg[idx[i], 0], v_avg[idx[i], 1], v_avg[idx[i], 2]) < 2.0 * stall_speed
            near_any = False
            nearest = 0
            for k in range(n_obs):
                near_any |= rho[i, k] < d_l
                if rho[i, k] < rho[i, nearest]:
                    nearest = k
            if slow and dist[i] > stall_goal_dist and opposing and near_any and vortex[nearest] == 0:
                new[nearest] = True
                any_new = True
        if any_new:
            signs = vortex_direction(q, goals, c, np.flatnonzero(new))
            for k, sgn in zip(np.flatnonzero(new), signs):
                vortex[k] = sgn
    any_on = False
    for k in range(n_obs):
        any_on |= vortex[k] != 0
    if not any_on:
        return f_att, f
    # ahead: the obstacle lies towards the drone's goal (-normal . goal direction > 0)
    ahead = np.empty((n, n_obs))
    for k in range(n_obs):
        passed = True
        for i in range(n):
            a = min(max(-(normal[i, k, 0] * u[i, 0] + normal[i, k, 1] * u[i, 1]), 0.0), 1.0)
            a = a * (1.0 if rho[i, k] < d_l else 0.0)
            ahead[i, k] = a
            passed &= not a > 0.1
        if passed:                     # passed (or left): release
            vortex[k] = 0
    for i in range(n):
        s0 = s1 = 0.0
        for k in range(n_obs):
            sgn = float(vortex[k])
            w = min(max(1.0 - rho[i, k] / d_l, 0.0), 1.0) * ahead[i, k] if vortex[k] != 0 else 0.0
            s0 += w * (-normal[i, k, 1] * sgn)
            s1 += w * (normal[i, k, 0] * sgn)
        f[i, 0] += vortex_gain * s0
        f[i, 1] += vortex_gain * s1
    return f_att, f


# ---- reference limits ------------------------------------------------------------------------
@njit(**_JIT)
def speed_governor(f, vel, max_speed, approach_gain):
    """reference.speed_governor."""
    n = f.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        speed = _norm3(vel[i, 0], vel[i, 1], vel[i, 2])
        s = max(speed, 1e-9)
        u0, u1, u2 = vel[i, 0] / s, vel[i, 1] / s, vel[i, 2] / s
        along = f[i, 0] * u0 + f[i, 1] * u1 + f[i, 2] * u2
        room = approach_gain * max(max_speed - speed, 0.0)
        cut = max(along - room, 0.0)
        out[i, 0], out[i, 1], out[i, 2] = f[i, 0] - cut * u0, f[i, 1] - cut * u1, f[i, 2] - cut * u2
    return out


@njit(**_JIT)
def feasible_scale(a, vel, off, z_max, z_min, tan_t, drag, g):
    """reference.feasible_scale: (N, 2) [s_xy, s_z]."""
    n = a.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        az, off_z = a[i, 2], off[i, 2]
        up, down = az > 0, az < 0
        a0, a1 = a[i, 0], a[i, 1]
        b0 = off[i, 0] + drag * vel[i, 0]
        b1 = off[i, 1] + drag * vel[i, 1]
        s_z = ((z_max if up else z_min) - off_z) / az if (up or down) else 1.0
        # a downward pull shrinks the cone: keep enough g + a_z for the horizontal offset
        s_cone = (g + off_z - math.sqrt(b0 * b0 + b1 * b1) / tan_t) / -az if down else 1.0
        s_z = _clip01_nan0(_nmin(s_z, s_cone))
        out[i, 1] = s_z
        radius = tan_t * max(g + off_z + s_z * az, 0.0)
        qa = a0 * a0 + a1 * a1
        qb = a0 * b0 + a1 * b1
        qc = (b0 * b0 + b1 * b1) - radius * radius
        disc = qb * qb - qa * qc
        if qa <= 1e-18:
            s_xy = 1.0 if qc <= 0 else 0.0
        elif disc < 0:
            # the pull's line misses the cone (only when the offset is outside): as near as it goes
            s_xy = -qb / qa
        else:
            root = math.sqrt(disc)
            upper = (-qb + root) / qa
            # offset outside the cone (drag at speed, a lowered cone) and the pull leads in: take
            # it, or all of it when even s = 1 stays short. Refusing every pull there froze the
            # reference at a speed the drag alone held at the cone's edge (it flew on past the goal).
            s_xy = upper if qc <= 0 or (-qb - root) / qa <= 1.0 else 1.0
        out[i, 0] = _clip01_nan0(s_xy)
    return out


@njit(**_JIT)
def limit_acceleration(acc, vel, z_min, z_max, tan_t, drag, g):
    """reference.limit_acceleration."""
    n = acc.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        az = min(max(acc[i, 2], z_min), z_max)
        out[i, 2] = az
        cap = tan_t * max(g + az, 0.0)
        d0, d1 = drag * vel[i, 0], drag * vel[i, 1]
        t0, t1 = acc[i, 0] + d0, acc[i, 1] + d1
        scale = min(1.0, cap / max(math.sqrt(t0 * t0 + t1 * t1), 1e-12))
        out[i, 0], out[i, 1] = t0 * scale - d0, t1 * scale - d1
    return out


@njit(**_JIT)
def rate_limit(acc, acc_prev, max_step, uniform):
    """reference.rate_limit."""
    n = acc.shape[0]
    step = acc - acc_prev
    frac = np.empty(n)
    for i in range(n):
        frac[i] = min(1.0, max_step / max(_norm3(step[i, 0], step[i, 1], step[i, 2]), 1e-12))
    out = np.empty((n, 3))
    if uniform and n:
        f = frac.min()
        for i in range(n):
            for a in range(3):
                out[i, a] = acc_prev[i, a] + step[i, a] * f
        return out
    for i in range(n):
        for a in range(3):
            out[i, a] = acc_prev[i, a] + step[i, a] * frac[i]
    return out


@njit(**_JIT)
def limit_speed(vel, max_speed):
    """reference.limit_speed."""
    n = vel.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        s = min(1.0, max_speed / max(_norm3(vel[i, 0], vel[i, 1], vel[i, 2]), 1e-12))
        for a in range(3):
            out[i, a] = vel[i, a] * s
    return out


@njit(**_JIT)
def remove_rotation(q, a):
    """reference.remove_rotation."""
    n = q.shape[0]
    qm = q[0].copy()
    am = a[0].copy()
    for i in range(1, n):
        for k in range(3):
            qm[k] += q[i, k]
            am[k] += a[i, k]
    qm /= n
    am /= n
    r = np.empty((n, 3))
    for i in range(n):
        for k in range(3):
            r[i, k] = q[i, k] - qm[k]
    trace = pairwise_sum((r * r).ravel())
    inertia = np.empty((3, 3))
    for x in range(3):
        for y in range(3):
            s = 0.0              # r.T @ r as numpy's BLAS call sums it: fused multiply-adds in row order
            for i in range(n):
                s = _fma(r[i, x], r[i, y], s)
            inertia[x, y] = (trace if x == y else 0.0) - s
    torque = np.zeros(3)
    for i in range(n):
        b0, b1, b2 = a[i, 0] - am[0], a[i, 1] - am[1], a[i, 2] - am[2]
        c0 = r[i, 1] * b2 - r[i, 2] * b1
        c1 = r[i, 2] * b0 - r[i, 0] * b2
        c2 = r[i, 0] * b1 - r[i, 1] * b0
        if i == 0:
            torque[0], torque[1], torque[2] = c0, c1, c2
        else:
            torque[0] += c0
            torque[1] += c1
            torque[2] += c2
    i00, i01, i02 = inertia[0, 0], inertia[0, 1], inertia[0, 2]
    i11, i12, i22 = inertia[1, 1], inertia[1, 2], inertia[2, 2]
    det = i00 * (i11 * i22 - i12 * i12) - i01 * (i01 * i22 - i12 * i02) + i02 * (i01 * i12 - i11 * i02)
    if abs(det) <= 1e-9 * max(i00 + i11 + i22, 1e-12) ** 3.0:
        return a.copy()
    alpha = np.linalg.solve(inertia, torque)
    out = np.empty((n, 3))
    for i in range(n):
        out[i, 0] = a[i, 0] - (alpha[1] * r[i, 2] - alpha[2] * r[i, 1])
        out[i, 1] = a[i, 1] - (alpha[2] * r[i, 0] - alpha[0] * r[i, 2])
        out[i, 2] = a[i, 2] - (alpha[0] * r[i, 1] - alpha[1] * r[i, 0])
    return out


# ---- separation ------------------------------------------------------------------------------
@njit(**_JIT)
def close_pairs(q, radius):
    """reference.close_pairs: pairs (K, 2) closer than radius in the order of np.triu_indices,
    their offsets q_i - q_j (K, 3) and distances (K,). Sort and sweep along x: candidates are the
    points within radius in x, so a spread fleet costs ~N log N, not N^2."""
    n = q.shape[0]
    if n < 2 or not radius > 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3)), np.zeros(0)
    order = np.argsort(q[:, 0], kind="mergesort")
    keys = []
    for s in range(n):
        a = order[s]
        for t in range(s + 1, n):
            b = order[t]
            if q[b, 0] - q[a, 0] >= radius:
                break
            i, j = (a, b) if a < b else (b, a)
            d0, d1, d2 = q[i, 0] - q[j, 0], q[i, 1] - q[j, 1], q[i, 2] - q[j, 2]
            if _norm3(d0, d1, d2) < radius:
                keys.append(i * n + j)
    karr = np.sort(np.array(keys, dtype=np.int64))
    k = karr.shape[0]
    pairs = np.empty((k, 2), np.int64)
    diff = np.empty((k, 3))
    dist = np.empty(k)
    for p in range(k):
        i, j = karr[p] // n, karr[p] % n
        pairs[p, 0], pairs[p, 1] = i, j
        for a in range(3):
            diff[p, a] = q[i, a] - q[j, a]
        dist[p] = _norm3(diff[p, 0], diff[p, 1], diff[p, 2])
    return pairs, diff, dist


@njit(cache=True, inline="always")
def _apart(diff, dist, p):
    """Unit vector from j to i of pair p; coincident pairs separate along east (deterministic)."""
    if dist[p] > 1e-9:
        s = max(dist[p], 1e-9)
        return diff[p, 0] / s, diff[p, 1] / s, diff[p, 2] / s
    return 1.0, 0.0, 0.0


@njit(**_JIT)
def separation_force(q, min_separation, gain, separation_range):
    """reference.separation_force."""
    n = q.shape[0]
    out = np.zeros((n, 3))
    r = separation_range * min_separation
    pairs, diff, dist = close_pairs(q, r)
    k = pairs.shape[0]
    if k == 0 or gain == 0.0:
        return out
    f = np.empty((k, 3))
    floor = 0.05 * min_separation
    for p in range(k):
        mag = gain * (r / max(dist[p], floor) - 1.0)
        u0, u1, u2 = _apart(diff, dist, p)
        f[p, 0], f[p, 1], f[p, 2] = mag * u0, mag * u1, mag * u2
    for p in range(k):          # (np.add.at over the first members, then the second)
        for a in range(3):
            out[pairs[p, 0], a] += f[p, a]
    for p in range(k):
        for a in range(3):
            out[pairs[p, 1], a] += -f[p, a]
    return out


@njit(**_JIT)
def enforce_separation(q, v, min_separation):
    """reference.enforce_separation: (q, v) as new arrays."""
    pairs, diff, dist = close_pairs(q, min_separation)
    k = pairs.shape[0]
    qo, vo = q.copy(), v.copy()
    if k == 0:
        return qo, vo
    u = np.empty((k, 3))
    push = np.empty((k, 3))
    for p in range(k):
        u[p, 0], u[p, 1], u[p, 2] = _apart(diff, dist, p)
        h = 0.5 * (min_separation - dist[p])
        for a in range(3):
            push[p, a] = h * u[p, a]
    for p in range(k):
        for a in range(3):
            qo[pairs[p, 0], a] += push[p, a]
    for p in range(k):
        for a in range(3):
            qo[pairs[p, 1], a] += -push[p, a]
    dv = np.empty((k, 3))
    for p in range(k):
        i, j = pairs[p, 0], pairs[p, 1]
        closing = min((v[i, 0] - v[j, 0]) * u[p, 0] + (v[i, 1] - v[j, 1]) * u[p, 1]
                      + (v[i, 2] - v[j, 2]) * u[p, 2], 0.0)
        h = 0.5 * closing
        for a in range(3):
            dv[p, a] = h * u[p, a]
    for p in range(k):
        for a in range(3):
            vo[pairs[p, 0], a] += -dv[p, a]
    for p in range(k):
        for a in range(3):
            vo[pairs[p, 1], a] += dv[p, a]
    return qo, vo


# ---- leash (coordinator) ---------------------------------------------------------------------
@njit(**_JIT)
def lead(q, v, meas, follow, min_speed):
    """ReferenceFormation._lead."""
    n = q.shape[0]
    e = np.empty((n, 3))
    for i in range(n):
        speed = _norm3(v[i, 0], v[i, 1], v[i, 2])
        s = max(speed, 1e-9)
        moving = speed > min_speed
        u0 = v[i, 0] / s if moving else 0.0
        u1 = v[i, 1] / s if moving else 0.0
        u2 = v[i, 2] / s if moving else 0.0
        if follow[i]:
            e0, e1, e2 = q[i, 0] - meas[i, 0], q[i, 1] - meas[i, 1], q[i, 2] - meas[i, 2]
        else:
            e0 = e1 = e2 = 0.0
        back = min(e0 * u0 + e1 * u1 + e2 * u2, 0.0)
        e[i, 0], e[i, 1], e[i, 2] = e0 - back * u0, e1 - back * u1, e2 - back * u2
    return e


@njit(**_JIT)
def leash(q, v, meas, follow, min_speed, deadband, gain):
    """ReferenceFormation._leash."""
    e = lead(q, v, meas, follow, min_speed)
    for i in range(e.shape[0]):
        dist = _norm3(e[i, 0], e[i, 1], e[i, 2])
        pull = gain * max(dist - deadband, 0.0) / max(dist, 1e-9)
        for a in range(3):
            e[i, a] = -pull * e[i, a]
    return e


@njit(**_JIT)
def hard_leash(q, v, meas, follow, min_speed, max_lead):
    """ReferenceFormation._hard_leash: (q, v) as new arrays."""
    e = lead(q, v, meas, follow, min_speed)
    qo, vo = q.copy(), v.copy()
    for i in range(e.shape[0]):
        dist = _norm3(e[i, 0], e[i, 1], e[i, 2])
        if not dist > max_lead:
            continue
        u0, u1, u2 = e[i, 0] / dist, e[i, 1] / dist, e[i, 2] / dist
        back = dist - max_lead
        qo[i, 0] -= back * u0
        qo[i, 1] -= back * u1
        qo[i, 2] -= back * u2
        cut = max(v[i, 0] * u0 + v[i, 1] * u1 + v[i, 2] * u2, 0.0)
        vo[i, 0] -= cut * u0
        vo[i, 1] -= cut * u1
        vo[i, 2] -= cut * u2
    return qo, vo


# ---- constraint system (dynamics) ------------------------------------------------------------
@njit(**_JIT)
def constraint_system(q, v, forces, edges, desired, incidence, target, size, ks, kd, drag, dt):
    """ConstraintDynamics' linear system: the matrix entries summed into a flat array of `size`
    (the dense matrix or the sparse factor's storage; entry k goes to target[k], skipped where < 0, in the
    order of ConstraintDynamics.__init__'s COO list) and the right-hand sides (1 + K, 3N):
    v - dt Ks J^T rho, then dt f for each of the K forces (K, N, 3).

    J^T rho = D (u rho) with D the (N, E) incidence matrix: given (dense fleets), as a BLAS
    product like numpy's (its kernel's summation order); empty (sparse fleets), summed per
    vehicle in edge order, as the CSR product did."""
    n = q.shape[0]
    e = edges.shape[0]
    dof = 3 * n
    nf = forces.shape[0]
    rhs = np.empty((1 + nf, dof))
    u = np.empty((e, 3))
    w = np.empty((e, 3))
    for k in range(e):
        i, j = edges[k, 0], edges[k, 1]
        d0, d1, d2 = q[i, 0] - q[j, 0], q[i, 1] - q[j, 1], q[i, 2] - q[j, 2]
        res = (d0 * d0 + d1 * d1 + d2 * d2) - desired[k] * desired[k]
        u[k, 0], u[k, 1], u[k, 2] = 2.0 * d0, 2.0 * d1, 2.0 * d2
        for a in range(3):
            w[k, a] = u[k, a] * res
    if incidence.shape[0]:
        jt = incidence @ w
    else:
        jt = np.zeros((n, 3))
        for k in range(e):
            i, j = edges[k, 0], edges[k, 1]
            for a in range(3):
                jt[i, a] += w[k, a]
                jt[j, a] -= w[k, a]
    c = dt * ks
    for i in range(n):
        for a in range(3):
            rhs[0, 3 * i + a] = v[i, a] - c * jt[i, a]
            for f in range(nf):
                rhs[1 + f, 3 * i + a] = dt * forces[f, i, a]
    out = np.zeros(size)
    diag = 1.0 + dt * drag
    for p in range(dof):
        if target[p] >= 0:
            out[target[p]] += diag
    b = dt * kd + dt * dt * ks
    base = dof
    for block in range(4):       # blocks (i, i), (j, j), (i, j), (j, i) of every edge
        sign = 1.0 if block < 2 else -1.0
        for k in range(e):
            for x in range(3):
                for y in range(3):
                    bo = b * (u[k, x] * u[k, y])
                    t = target[base + 9 * k + 3 * x + y]
                    if t >= 0:
                        out[t] += bo if sign > 0 else -bo
        base += 9 * e
    return out, rhs


# ---- sparse Cholesky (dynamics, large fleets) ------------------------------------------------
@njit(cache=True, inline="always")
def _axpy(a, x, y):
    """y += a x over equal-length views (indexed from 0, so LLVM vectorises it: no wraparound)."""
    for r in range(y.shape[0]):
        y[r] = _fma(x[r], a, y[r])


@njit(cache=True, inline="always")
def _rank3(x0, x1, x2, a0, a1, a2):
    """a_j += x0 x0[j] + x1 x1[j] + x2 x2[j] for j = 0, 1, 2: three columns into the three
    target columns of their first three rows, each column loaded once."""
    y00, y01, y02 = x0[0], x0[1], x0[2]
    y10, y11, y12 = x1[0], x1[1], x1[2]
    y20, y21, y22 = x2[0], x2[1], x2[2]
    for r in range(a0.shape[0]):
        v0, v1, v2 = x0[r], x1[r], x2[r]
        a0[r] = _fma(v2, y20, _fma(v1, y10, _fma(v0, y00, a0[r])))
        a1[r] = _fma(v2, y21, _fma(v1, y11, _fma(v0, y01, a1[r])))
        a2[r] = _fma(v2, y22, _fma(v1, y12, _fma(v0, y02, a2[r])))


@njit(cache=True, inline="always")
def _spread3(x, a, y, b, z, c, u):
    """y += a x, z += b x, u += c x: one column into three right-hand sides."""
    for r in range(x.shape[0]):
        y[r] = _fma(x[r], a, y[r])
        z[r] = _fma(x[r], b, z[r])
        u[r] = _fma(x[r], c, u[r])


@njit(cache=True, inline="always")
def _dot3(x, y, z, u):
    """(x . y, x . z, x . u), each in 2 partial sums (LLVM vectorises no single-sum
    floating-point reduction without fastmath)."""
    n = x.shape[0]
    m = n - n % 2
    y0 = y1 = z0 = z1 = u0 = u1 = 0.0
    for r in range(0, m, 2):
        y0 = _fma(x[r], y[r], y0)
        y1 = _fma(x[r + 1], y[r + 1], y1)
        z0 = _fma(x[r], z[r], z0)
        z1 = _fma(x[r + 1], z[r + 1], z1)
        u0 = _fma(x[r], u[r], u0)
        u1 = _fma(x[r + 1], u[r + 1], u1)
    if m < n:
        y0 = _fma(x[m], y[m], y0)
        z0 = _fma(x[m], z[m], z0)
        u0 = _fma(x[m], u[m], u0)
    return y0 + y1, z0 + z1, u0 + u1


@njit(**_JIT)
def sparse_cholesky(flat, col0, width, length, off, rows, rows_ptr, upd_ptr, upd_d, upd_p, upd_q, upd_rel, rel):
    """In place A = L L^T of ConstraintDynamics' supernodal storage (its _sparse_structure):
    supernode s owns the columns col0[s] .. + width[s], stored column by column from off[s],
    each column over the rows rows[rows_ptr[s]:] (length[s] of them, its own columns first).
    Left-looking: before s is factored, every earlier supernode d whose rows reach into s
    (update u: rows p .. q of d are columns of s) subtracts L_d[p:] L_d[p:q]^T, scattered to the
    positions rel[upd_rel[u]:] of s's rows; then s's own columns, left-looking too. Widths are
    multiples of 3 (3 dofs a vehicle), so columns go three a pass. Returns 0, or the 1-based
    column whose pivot was not positive (the matrix was not positive definite)."""
    tmp = np.empty((3, length.max()))
    for s in range(col0.shape[0]):
        w, ms, o = width[s], length[s], off[s]
        for u in range(upd_ptr[s], upd_ptr[s + 1]):
            d, p, q, rp = upd_d[u], upd_p[u], upd_q[u], upd_rel[u]
            ld, od = length[d], off[d]
            m = ld - p
            for c in range(0, q - p, 3):          # a vehicle's three target columns together
                a0, a1, a2 = tmp[0, :m - c], tmp[1, :m - c], tmp[2, :m - c]
                a0[:] = 0.0
                a1[:] = 0.0
                a2[:] = 0.0
                for k in range(0, width[d], 3):
                    b0 = od + k * ld + p + c
                    x0, x1, x2 = flat[b0:b0 + m - c], flat[b0 + ld:b0 + ld + m - c], flat[b0 + 2 * ld:b0 + 2 * ld + m - c]
                    _rank3(x0, x1, x2, a0, a1, a2)
                tc = rows[rows_ptr[d] + p + c] - col0[s]
                at = rel[rp + c:rp + m]
                for j, acc in enumerate((a0, a1, a2)):
                    dst = flat[o + (tc + j) * ms:]
                    for r in range(j, acc.shape[0]):    # (rows above j: the upper triangle)
                        dst[at[r]] -= acc[r]
        for g in range(0, w, 3):      # the supernode's own columns, a vehicle at a time
            a0, a1, a2 = tmp[0, :ms - g], tmp[1, :ms - g], tmp[2, :ms - g]
            a0[:] = 0.0
            a1[:] = 0.0
            a2[:] = 0.0
            for k in range(0, g, 3):
                b0 = o + k * ms + g
                _rank3(flat[b0:b0 + ms - g], flat[b0 + ms:b0 + 2 * ms - g], flat[b0 + 2 * ms:b0 + 3 * ms - g], a0, a1, a2)
            for c2 in range(g, g + 3):
                tgt = flat[o + c2 * ms + c2:o + (c2 + 1) * ms]
                acc = (a0, a1, a2)[c2 - g][c2 - g:]
                for r in range(tgt.shape[0]):
                    tgt[r] -= acc[r]
                for k in range(g, c2):
                    bk = o + k * ms
                    _axpy(-flat[bk + c2], flat[bk + c2:bk + ms], tgt)
                piv = tgt[0]
                if not piv > 0.0:
                    return col0[s] + c2 + 1
                dg = math.sqrt(piv)
                tgt[0] = dg
                for r in range(1, tgt.shape[0]):
                    tgt[r] /= dg
    return 0


@njit(**_JIT)
def sparse_solve(flat, col0, width, length, off, rows, rows_ptr, perm, b):
    """x with L L^T x = b for each row of b (K, dof) (L from sparse_cholesky, of the matrix
    reordered so that its dof k is dof perm[k]); three right-hand sides a sweep (padded with
    zeros), so each factor column is read once for the three."""
    nr, dof = b.shape
    nz = nr + (-nr) % 3
    z = np.zeros((nz, dof))
    for f in range(nr):
        for k in range(dof):
            z[f, k] = b[f, perm[k]]
    g = np.empty((3, length.max()))
    for f0 in range(0, nz, 3):
        z0, z1, z2 = z[f0], z[f0 + 1], z[f0 + 2]
        for sweep in range(2):
            forward = sweep == 0               # L y = b, then L^T x = y
            for i in range(col0.shape[0]):
                s = i if forward else col0.shape[0] - 1 - i
                w, ms, o, c0 = width[s], length[s], off[s], col0[s]
                at = rows[rows_ptr[s] + w:rows_ptr[s] + ms]
                nb = at.shape[0]
                g0, g1, g2 = g[0, :nb], g[1, :nb], g[2, :nb]
                for r in range(nb):
                    g0[r], g1[r], g2[r] = z0[at[r]], z1[at[r]], z2[at[r]]
                o0, o1, o2 = z0[c0:c0 + w], z1[c0:c0 + w], z2[c0:c0 + w]
                for j in range(w):
                    c = j if forward else w - 1 - j
                    col = flat[o + c * ms:o + (c + 1) * ms]
                    if forward:
                        y0, y1, y2 = o0[c] / col[c], o1[c] / col[c], o2[c] / col[c]
                        o0[c], o1[c], o2[c] = y0, y1, y2
                        _spread3(col[c + 1:w], -y0, o0[c + 1:], -y1, o1[c + 1:], -y2, o2[c + 1:])
                        _spread3(col[w:], -y0, g0, -y1, g1, -y2, g2)
                    else:
                        a0, a1, a2 = _dot3(col[c + 1:w], o0[c + 1:], o1[c + 1:], o2[c + 1:])
                        b0, b1, b2 = _dot3(col[w:], g0, g1, g2)
                        o0[c] = (o0[c] - a0 - b0) / col[c]
                        o1[c] = (o1[c] - a1 - b1) / col[c]
                        o2[c] = (o2[c] - a2 - b2) / col[c]
                if forward:
                    for r in range(nb):
                        z0[at[r]], z1[at[r]], z2[at[r]] = g0[r], g1[r], g2[r]
    x = np.empty((nr, dof))
    for f in range(nr):
        for k in range(dof):
            x[f, perm[k]] = z[f, k]
    return x


# ---- the coordinator's sub-step (Coordinator.step) -------------------------------------------
@njit(**_JIT)
def coordinator_forces(q, v, goals, meas, follow, dt, idx, att, obs, prm, stall_time, best_dist,
                       v_avg, vortex, sep, tether, drag_per_s, lim):
    """(f_goal, f_avoid) of one sub-step: the field, separation, leash and drag, the goal part
    capped (limit_acceleration, speed_governor). sep = (min_separation, gain, range);
    tether = (min_speed, deadband, gain); lim = (z_min, z_max, tan_t, vehicle_drag, g,
    max_speed, approach_gain)."""
    z_min, z_max, tan_t, vehicle_drag, g, max_speed, approach_gain = lim
    f_goal, f_avoid = field_force(q, v, goals, dt, idx, att, obs, prm, stall_time, best_dist, v_avg, vortex)
    f_goal = f_goal + separation_force(q, sep[0], sep[1], sep[2])
    f_goal = f_goal + (leash(q, v, meas, follow, tether[0], tether[1], tether[2]) - drag_per_s * v)
    f_goal = speed_governor(limit_acceleration(f_goal, v, z_min, z_max, tan_t, vehicle_drag, g), v,
                            max_speed, approach_gain)
    return f_goal, f_avoid


@njit(**_JIT)
def coordinator_integrate(q, v, a_corr, a_goal, a_avoid, a_ext_prev, coupled, lim, max_step,
                          min_separation, dt):
    """The rest of one sub-step after the constraint solve: (q+, v+, acc, a_ext)."""
    z_min, z_max, tan_t, vehicle_drag, g, max_speed, _ = lim
    n = q.shape[0]
    if coupled:
        a_avoid = remove_rotation(q, a_avoid)
    a_ext = a_goal + a_avoid
    s = feasible_scale(a_ext, v, a_corr, z_max, z_min, tan_t, vehicle_drag, g)
    if coupled:
        s_xy, s_z = s[:, 0].min(), s[:, 1].min()
        for i in range(n):
            a_ext[i, 0] *= s_xy
            a_ext[i, 1] *= s_xy
            a_ext[i, 2] *= s_z
    else:
        for i in range(n):
            a_ext[i, 0] *= s[i, 0]
            a_ext[i, 1] *= s[i, 0]
            a_ext[i, 2] *= s[i, 1]
    a_ext = rate_limit(a_ext, a_ext_prev, max_step, coupled)
    acc = limit_acceleration(a_corr + a_ext, v, z_min, z_max, tan_t, vehicle_drag, g)
    v_new = limit_speed(v + acc * dt, max_speed)
    acc = (v_new - v) / dt
    q_new, v_new = enforce_separation(q + v_new * dt, v_new, min_separation)
    return q_new, v_new, acc, a_ext

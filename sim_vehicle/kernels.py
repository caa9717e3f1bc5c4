"""Compiled (numba) inner loops of the physics step and the cascaded controller.

Why compiled: at 250 Hz the numpy versions spent their time in ~150 small-array calls per step
(1.6 ms a step for one vehicle on a 2-core test machine, whatever the fleet size up to ~10), so
three vehicles at speedup 4 needed more than a core. A loop over vehicles with scalar arithmetic
compiled by numba does the same arithmetic in microseconds. `cache=True` keeps the machine code
beside this file, so only the first process after an install pays the compile.

The arithmetic is written to match, operation for operation, the array formulas documented in
physics.py and controller.py (the same expressions and evaluation order where it matters).
Frames: NED world, FRD body, quaternions [w, x, y, z] body -> world.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from contracts.feedforward import carry
from contracts.constants import GRAVITY_MPS2   # a global: numba freezes it into the code

# A stamped setpoint carried along its feed-forward, per axis (the helper bridge uses on arrays)
_carry = njit(inline="always")(carry)


@njit(cache=True, inline="always")
def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@njit(cache=True)
def limits_ok(xy_vel_max, z_vel_max_up, z_vel_max_dn, tilt_max):
    """Every speed limit finite and > 0, every tilt limit in (0, pi/2) (NaN fails)."""
    for i in range(xy_vel_max.shape[0]):
        if not (0.0 < xy_vel_max[i] < np.inf and 0.0 < z_vel_max_up[i] < np.inf
                and 0.0 < z_vel_max_dn[i] < np.inf and 0.0 < tilt_max[i] < np.pi / 2):
            return False
    return True


@njit(cache=True)
def physics_step(cmd, pos, vel, quat, omega, motor, health, air_vel, acc, on_ground,
                 lag, alloc, inertia, drag, mass, f_max, dt):
    """Advance every vehicle by dt in place (see QuadFleet.step); cmd (n, 4) normalised commands;
    drag (n, 3), mass (n,) and f_max (n,) per vehicle (an airframe spread)."""
    n = pos.shape[0]
    thrust = np.empty(4)
    wrench = np.empty(4)   # T, tau_x, tau_y, tau_z
    a = np.empty(3)
    for i in range(n):
        for j in range(4):
            c = cmd[i, j]
            if math.isnan(c) or c < 0.0:   # NaN would poison the state for good: motor off
                c = 0.0
            elif c > 1.0:
                c = 1.0
            motor[i, j] += (c - motor[i, j]) * lag
            thrust[j] = motor[i, j] * health[i, j] * f_max[i]
        for k in range(4):
            wrench[k] = (thrust[0] * alloc[k, 0] + thrust[1] * alloc[k, 1]
                         + thrust[2] * alloc[k, 2] + thrust[3] * alloc[k, 3])
        w, x, y, z = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        bz0 = 2 * (x * z + w * y)           # body z in NED: column 2 of the rotation matrix
        bz1 = 2 * (y * z - w * x)
        bz2 = 1 - 2 * (x * x + y * y)
        m = mass[i]
        a[0] = (-bz0 * wrench[0] + -drag[i, 0] * (vel[i, 0] - air_vel[i, 0])) / m
        a[1] = (-bz1 * wrench[0] + -drag[i, 1] * (vel[i, 1] - air_vel[i, 1])) / m
        a[2] = (-bz2 * wrench[0] + -drag[i, 2] * (vel[i, 2] - air_vel[i, 2])) / m + GRAVITY_MPS2
        if pos[i, 2] >= 0.0 and a[2] >= 0.0:   # resting on the ground while the net force pushes down
            a[:] = 0.0
            vel[i, :] = 0.0
        o0, o1, o2 = omega[i, 0], omega[i, 1], omega[i, 2]
        j0, j1, j2 = inertia[0] * o0, inertia[1] * o1, inertia[2] * o2
        omega[i, 0] = o0 + (wrench[1] - (o1 * j2 - o2 * j1)) / inertia[0] * dt
        omega[i, 1] = o1 + (wrench[2] - (o2 * j0 - o0 * j2)) / inertia[1] * dt
        omega[i, 2] = o2 + (wrench[3] - (o0 * j1 - o1 * j0)) / inertia[2] * dt
        for k in range(3):
            vel[i, k] += a[k] * dt
            pos[i, k] += vel[i, k] * dt
        # exponential map of the body-rate increment
        h0, h1, h2 = 0.5 * omega[i, 0] * dt, 0.5 * omega[i, 1] * dt, 0.5 * omega[i, 2] * dt
        angle = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        sinc = math.sin(angle) / angle if angle > 0.0 else 1.0
        qw, qx, qy, qz = _qmul(w, x, y, z, math.cos(angle), h0 * sinc, h1 * sinc, h2 * sinc)
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = qw / norm, qx / norm, qy / norm, qz / norm
        ground = pos[i, 2] >= 0.0
        if ground:   # touchdown or resting: no sinking, no sliding, no tipping over
            pos[i, 2] = 0.0
            vel[i, :] = 0.0
            a[:] = 0.0
            omega[i, :] = 0.0
            qw, qx, qy, qz = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
            half_yaw = 0.5 * math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
            quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw)
        on_ground[i] = ground
        acc[i, :] = a


@njit(cache=True, inline="always")
def _sqrt_gain(mag, p, second_ord_lim, dt):
    """ArduPilot's sqrt_controller as a gain on an error of size `mag`: P near the target,
    sqrt(2 a |err|) beyond the linear zone (so the correction can be stopped within the limit),
    never more than the whole error in one dt."""
    lin = second_ord_lim / (p * p)
    out = p * mag if mag <= lin else math.sqrt(2.0 * second_ord_lim * (mag - 0.5 * lin))
    return min(out, mag / dt) / mag if mag > 0.0 else 0.0


@njit(cache=True, inline="always")
def _clip_norm(x, y, lim):
    m = math.hypot(x, y)
    return (x, y) if m <= lim else (x * lim / m, y * lim / m)


@njit(cache=True)
def _shape(i, ax, m, p_in, v_in, a_in, pos_given, sp, sv, sa, acc_max, jerk_max, v_max, dt):
    """One step of ArduPilot's shape_pos_vel_accel(_xy) on axes ax[:m] (x, y together: their
    limits on the norm, as AC_PosControl's; or z alone): the shaped target (sp, sv, sa)[i] moves
    towards the input position (plus velocity feed-forward, or velocity alone) with its
    acceleration bounded by acc_max and changing at most at jerk_max. KPv = jerk / (2 accel) and
    KPa = jerk / accel are AC_PosControl's time constants."""
    kpv, kpa = 0.5 * jerk_max / acc_max, jerk_max / acc_max
    e0 = p_in[ax[0]] - sp[i, ax[0]] if pos_given else 0.0
    e1 = (p_in[ax[1]] - sp[i, ax[1]] if pos_given else 0.0) if m == 2 else 0.0
    g = _sqrt_gain(math.hypot(e0, e1), kpv, acc_max, dt)
    vt0, vt1 = v_in[ax[0]] + g * e0, (v_in[ax[1]] + g * e1) if m == 2 else 0.0
    if m == 2:
        vt0, vt1 = _clip_norm(vt0, vt1, v_max[0])
    else:
        vt0 = min(max(vt0, -v_max[0]), v_max[1])
    d0, d1 = vt0 - sv[i, ax[0]], (vt1 - sv[i, ax[1]]) if m == 2 else 0.0
    g = _sqrt_gain(math.hypot(d0, d1), kpa, jerk_max, dt)
    at0, at1 = _clip_norm(g * d0 + a_in[ax[0]], (g * d1 + a_in[ax[1]]) if m == 2 else 0.0, acc_max)
    j0, j1 = _clip_norm(at0 - sa[i, ax[0]], (at1 - sa[i, ax[1]]) if m == 2 else 0.0, jerk_max * dt)
    for c in range(m):
        k = ax[c]
        sa[i, k] += j0 if c == 0 else j1
        sp[i, k] += sv[i, k] * dt + 0.5 * sa[i, k] * dt * dt
        sv[i, k] += sa[i, k] * dt


@njit(cache=True)
def controller_step(dt, t, pos, vel, acc, quat, omega, on_ground,
                    sp_pos, sp_vel, sp_acc, sp_yaw, sp_yaw_rate, stamp, has_stamp, stamp_age_max,
                    xy_vel_max, z_vel_max_up, z_vel_max_dn, tilt_max,
                    shaping, shape_acc_max, shape_jerk_max, shape_pos, shape_vel, shape_acc,
                    kp_pos, kp_vel, ki_vel, kd_vel, drag_ff, vel_i_max,
                    yaw_weight, att_gain, rate_p, rate_i, rate_d, rate_max, rate_i_max,
                    inertia, mass, t_min, t_max, mix, f_max,
                    vel_int, rate_int, prev_omega, acc_sp_out, rate_sp_out, cmd_out):
    """One control step for every vehicle (see CascadedController.update); updates the integrators,
    prev_omega, acc_sp_out, rate_sp_out and cmd_out in place."""
    n = pos.shape[0]
    vel_sp = np.empty(3)
    acc_sp = np.empty(3)
    vel_err = np.empty(3)
    vel_ctrl = np.empty(3, dtype=np.bool_)
    p_in, v_in, a_in = np.empty(3), np.empty(3), np.empty(3)
    pos_given, vel_given = np.empty(3, dtype=np.bool_), np.empty(3, dtype=np.bool_)
    xy_axes, z_axis = np.array([0, 1]), np.array([2, 2])
    lim = np.empty(2)
    rate_err = np.empty(3)
    torque = np.empty(3)
    thr = np.empty(4)
    yaw_t = np.empty(4)
    for i in range(n):
        airborne = not on_ground[i]
        # position P with velocity feed-forward, per axis (NaN = not given)
        for k in range(3):
            pg = not math.isnan(sp_pos[i, k])
            vg = not math.isnan(sp_vel[i, k])
            ag = not math.isnan(sp_acc[i, k])
            vff = sp_vel[i, k] if vg else 0.0
            aff = sp_acc[i, k] if ag else 0.0
            psp = sp_pos[i, k] if pg else 0.0
            if has_stamp:   # its age capped at stamp_age_max: a stale stream cannot run the target away
                psp, vc = _carry(psp, vff, aff, t - stamp[i], stamp_age_max)
                vff = vc if vg else 0.0
            p_in[k], v_in[k], a_in[k] = psp, vff, aff
            pos_given[k], vel_given[k], vel_ctrl[k] = pg, vg, pg or vg or not ag
        if shaping:
            # ArduCopter: the loops track a jerk-limited path to the setpoint, not the setpoint
            if not airborne:   # the path starts where the vehicle is (its pos_control init on takeoff)
                for k in range(3):
                    shape_pos[i, k], shape_vel[i, k], shape_acc[i, k] = pos[i, k], vel[i, k], 0.0
            for grp in range(2):
                ax, m = (xy_axes, 2) if grp == 0 else (z_axis, 1)
                if not (pos_given[ax[0]] or vel_given[ax[0]]):
                    continue
                lim[0], lim[1] = (xy_vel_max[i], xy_vel_max[i]) if grp == 0 else (z_vel_max_up[i], z_vel_max_dn[i])
                _shape(i, ax, m, p_in, v_in, a_in, pos_given[ax[0]], shape_pos, shape_vel, shape_acc,
                       shape_acc_max[grp], shape_jerk_max[grp], lim, dt)
                for c in range(m):   # a velocity-only setpoint flies the path it integrates to
                    k = ax[c]
                    p_in[k], v_in[k], a_in[k] = shape_pos[i, k], shape_vel[i, k], shape_acc[i, k]
                    pos_given[k] = True
        for k in range(3):
            vel_sp[k] = kp_pos[k] * (p_in[k] - pos[i, k]) + v_in[k] if pos_given[k] else v_in[k]
            acc_sp[k] = a_in[k]   # the velocity-loop part is added below, once vel_sp is clipped
        # clip to the limits: horizontal by norm (direction kept), vertical per direction
        scale = min(1.0, xy_vel_max[i] / max(math.hypot(vel_sp[0], vel_sp[1]), 1e-12))
        vel_sp[0] *= scale
        vel_sp[1] *= scale
        vel_sp[2] = min(max(vel_sp[2], -z_vel_max_up[i]), z_vel_max_dn[i])
        # velocity PID; an axis with only acceleration given skips it
        for k in range(3):
            vel_err[k] = vel_sp[k] - vel[i, k]
            pid = (kp_vel[k] * vel_err[k] + vel_int[i, k] - kd_vel[k] * acc[i, k] + drag_ff[k] * vel_sp[k]
                   if vel_ctrl[k] else 0.0)
            acc_sp[k] = pid + acc_sp[k]
        # thrust vector, vertical first, then horizontal within the tilt limit and thrust margin
        w0 = mass * acc_sp[0]
        w1 = mass * acc_sp[1]
        w2 = mass * (acc_sp[2] - GRAVITY_MPS2)
        up = min(max(-w2, t_min), t_max)
        z_sat = up != -w2
        xy_cap = min(math.tan(tilt_max[i]) * up, math.sqrt(max(t_max ** 2 - up ** 2, 0.0)))
        xy_scale = min(1.0, xy_cap / max(math.hypot(w0, w1), 1e-12))
        xy_sat = xy_scale < 1.0
        w0 *= xy_scale
        w1 *= xy_scale
        w2 = -up
        # anti-windup: integrate only where the thrust vector was not limited
        for k in range(3):
            sat = z_sat if k == 2 else xy_sat
            grow = vel_ctrl[k] and airborne and not sat
            v = vel_int[i, k] + (ki_vel[k] * vel_err[k] * dt if grow else 0.0)
            vel_int[i, k] = min(max(v, -vel_i_max), vel_i_max)
            acc_sp_out[i, k] = acc_sp[k]

        # attitude: body z opposite the thrust vector, heading from the yaw setpoint
        qw, qx, qy, qz = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r10 = 2 * (qx * qy + qw * qz)
        bz0 = 2 * (qx * qz + qw * qy)   # current body z (rotation column 2)
        bz1 = 2 * (qy * qz - qw * qx)
        bz2 = 1 - 2 * (qx * qx + qy * qy)
        r20, r21 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx)   # rotation row 2
        yaw_sp = math.atan2(r10, r00) if math.isnan(sp_yaw[i]) else sp_yaw[i]
        yaw_rate_ff = 0.0 if math.isnan(sp_yaw_rate[i]) else sp_yaw_rate[i]
        tn = max(math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-12)
        zs0, zs1, zs2 = -(w0 / tn), -(w1 / tn), -(w2 / tn)
        c, s = math.cos(yaw_sp), math.sin(yaw_sp)
        zx = c * zs0 + s * zs1
        zy = c * zs1 - s * zs0
        roll, pitch = math.atan2(-zy, math.hypot(zx, zs2)), math.atan2(zx, zs2)
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, spi = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw_sp / 2), math.sin(yaw_sp / 2)
        ps_w = cr * cp * cy + sr * spi * sy
        ps_x = sr * cp * cy - cr * spi * sy
        ps_y = cr * spi * cy + sr * cp * sy
        ps_z = cr * cp * sy - sr * spi * cy
        # PX4 AttitudeControl: tilt first (shortest rotation of body z), yaw with reduced weight
        cos_a = bz0 * zs0 + bz1 * zs1 + bz2 * zs2
        if 1.0 + cos_a < 1e-6:   # upside down: no unique shortest rotation, use the full setpoint
            dw, dx, dy, dz = ps_w, ps_x, ps_y, ps_z
        else:
            rw, rx, ry, rz = 1.0 + cos_a, bz1 * zs2 - bz2 * zs1, bz2 * zs0 - bz0 * zs2, bz0 * zs1 - bz1 * zs0
            rn = max(math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz), 1e-12)
            dw, dx, dy, dz = _qmul(rw / rn, rx / rn, ry / rn, rz / rn, qw, qx, qy, qz)
        mw, mx, my, mz = _qmul(dw, -dx, -dy, -dz, ps_w, ps_x, ps_y, ps_z)
        if mw < 0:
            mw, mz = -mw, -mz
        yw = math.cos(yaw_weight * math.acos(min(mw, 1.0)))
        yz = math.sin(yaw_weight * math.asin(min(max(mz, -1.0), 1.0)))
        dw, dx, dy, dz = _qmul(dw, dx, dy, dz, yw, 0.0, 0.0, yz)
        ew, ex, ey, ez = _qmul(qw, -qx, -qy, -qz, dw, dx, dy, dz)
        sign = -1.0 if ew < 0 else 1.0
        err = (ex * sign, ey * sign, ez * sign)
        row2 = (r20, r21, bz2)   # yaw-rate feed-forward is about world down, in body axes
        for k in range(3):
            r = att_gain[k] * 2.0 * err[k] + yaw_rate_ff * row2[k]
            r = min(max(r, -rate_max[k]), rate_max[k])
            rate_sp_out[i, k] = r
            rate_err[k] = r - omega[i, k]

        # body-rate PID (D on measured angular acceleration) plus gyroscopic compensation
        o0, o1, o2 = omega[i, 0], omega[i, 1], omega[i, 2]
        j0, j1, j2 = inertia[0] * o0, inertia[1] * o1, inertia[2] * o2
        gyro = (o1 * j2 - o2 * j1, o2 * j0 - o0 * j2, o0 * j1 - o1 * j0)
        for k in range(3):
            omega_dot = (omega[i, k] - prev_omega[i, k]) / dt
            prev_omega[i, k] = omega[i, k]
            ang_acc = rate_p[k] * rate_err[k] + rate_int[i, k] - rate_d[k] * omega_dot
            torque[k] = inertia[k] * ang_acc + gyro[k]
        # collective along the current body z (the part of the thrust vector we can produce now)
        collective = max(w0 * -bz0 + w1 * -bz1 + w2 * -bz2, 0.0)
        # mixer: roll/pitch keep priority over collective (it shifts to fit them), yaw gets the margin
        rp_lo, rp_hi = np.inf, -np.inf
        for j in range(4):
            rp = torque[0] * mix[j, 1] + torque[1] * mix[j, 2]
            thr[j] = rp
            yaw_t[j] = torque[2] * mix[j, 3]
            rp_lo, rp_hi = min(rp_lo, rp), max(rp_hi, rp)
        span = rp_hi - rp_lo
        rp_cut = span > f_max
        rp_scale = min(1.0, f_max / max(span, 1e-12))
        lo, hi = np.inf, -np.inf
        for j in range(4):
            thr[j] = collective * mix[j, 0] + thr[j] * rp_scale
            lo, hi = min(lo, thr[j]), max(hi, thr[j])
        shift = -lo if lo < 0 else (f_max - hi if hi > f_max else 0.0)
        room = np.inf
        for j in range(4):
            thr[j] += shift
            if yaw_t[j] > 0:
                room = min(room, (f_max - thr[j]) / yaw_t[j])
            elif yaw_t[j] < 0:
                room = min(room, -thr[j] / yaw_t[j])
        k_yaw = min(max(room, 0.0), 1.0)
        for j in range(4):
            cmd_out[i, j] = min(max((thr[j] + k_yaw * yaw_t[j]) / f_max, 0.0), 1.0)
        # anti-windup from the mixer (PX4's saturation feedback)
        for k in range(3):
            cut = rp_cut if k < 2 else k_yaw < 1.0
            grow = airborne and not cut
            v = rate_int[i, k] + (rate_i[k] * rate_err[k] * dt if grow else 0.0)
            rate_int[i, k] = min(max(v, -rate_i_max), rate_i_max)

"""The step-response flight the simulator is calibrated against, and its figures.

One profile (PROFILE) flown the same way on a real SITL (tests/data/record_sitl_traces.py), on a
`sim-vehicle` process, or on an in-process SimServer: take off to HOVER_ALT_M, hover, 2 m position
steps north / east / up / down and back, a 4 m/s north velocity step, a 3 m/s position+velocity ramp
south (feed-forward), hover again, land. Everything is timed on the VEHICLE's clock (time_boot_ms of
LOCAL_POSITION_NED / ATTITUDE): a loaded host slows a SITL's wall clock, not its own.

A trace is a dict of numpy arrays: `pos` (k, 7) t, x, y, z, vx, vy, vz (NED, local frame, as
reported); `att` (k, 4) t, roll, pitch, yaw; `truth` (k, 3) t, x, y when the vehicle reports its
true horizontal position (PX4 SIH's HIL_STATE_QUATERNION), else empty; `seg` (m, 8) per profile segment: start
time, end time, then the setpoint's x, y, z, vx, vy, vz at its start (NaN: not given).
`figures(trace)` turns it into the numbers the simulator is held to.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

HOVER_ALT_M = 5.0
STEP_M = 2.0
SETPOINT_HZ = 20.0            # the setpoint stream, in vehicle time (both autopilots want >= 2 Hz)
STEP_HOLD_S = 10.0            # each step and each return is held this long
MASK_POS = 0x0FF8             # position only (velocity, acceleration, yaw, yaw rate ignored)
MASK_VEL = 0x0FC7             # velocity only
MASK_POS_VEL = 0x0FC0         # position + velocity (feed-forward)


@dataclass(frozen=True)
class Segment:
    name: str
    duration_s: float
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)   # position from the hover point, NED
    vel: tuple[float, float, float] | None = None          # velocity (only, or as a ramp's feed-forward)
    ramp: bool = False                                     # position moves along vel from the segment's start


VEL_STEP_MPS, VEL_STEP_S = 4.0, 5.0
RAMP_MPS, RAMP_S = 3.0, 6.0
_AFTER_VEL = (VEL_STEP_MPS * VEL_STEP_S, 0.0, 0.0)   # roughly where the velocity step ends (nominal)

PROFILE = (
    Segment("hover", 20.0),
    Segment("north", STEP_HOLD_S, (STEP_M, 0, 0)), Segment("north_back", STEP_HOLD_S),
    Segment("east", STEP_HOLD_S, (0, STEP_M, 0)), Segment("east_back", STEP_HOLD_S),
    Segment("up", STEP_HOLD_S, (0, 0, -STEP_M)), Segment("up_back", STEP_HOLD_S),
    Segment("down", STEP_HOLD_S, (0, 0, STEP_M)), Segment("down_back", STEP_HOLD_S),
    Segment("vel_step", VEL_STEP_S, vel=(VEL_STEP_MPS, 0, 0)),
    Segment("vel_hold", STEP_HOLD_S),          # position hold where the velocity step left it
    Segment("ramp", RAMP_S, vel=(-RAMP_MPS, 0, 0), ramp=True),
    Segment("ramp_hold", STEP_HOLD_S),         # hold the ramp's end point
)
# The position steps alone (what the side-by-side SITL test compares, tests/sitl): PROFILE's start.
STEP_PROFILE = PROFILE[:9]
# Read from the vehicle before each flight and stored with its trace: the parameters its behaviour
# (and the persona's calibration) comes from.
PARAMS = {
    "px4": ("MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC",
            "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_D_ACC", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
            "MPC_TILTMAX_AIR", "MPC_THR_HOVER", "MPC_THR_MIN", "MPC_THR_MAX", "MPC_ACC_HOR_MAX", "MPC_ACC_HOR",
            "MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D",
            "MC_ROLLRATE_K", "MC_ROLLRATE_MAX", "MC_YAWRATE_MAX", "SIH_MASS", "SIH_IXX", "SIH_IYY", "SIH_IZZ",
            "SIH_T_MAX", "SIH_Q_MAX", "SIH_L_ROLL", "SIH_L_PITCH", "SIH_KDV", "SIH_KDW", "SIH_T_TAU",
            "EKF2_GPS_P_NOISE", "EKF2_GPS_DELAY", "EKF2_HGT_REF"),
    "ardupilot": ("PSC_POSXY_P", "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D", "PSC_VELXY_IMAX", "PSC_VELXY_FLTD",
                  "PSC_VELXY_FF", "PSC_POSZ_P", "PSC_VELZ_P", "PSC_ACCZ_P", "PSC_ACCZ_I", "PSC_JERK_XY",
                  "PSC_JERK_Z", "WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN",
                  "WPNAV_ACCEL_Z", "WPNAV_JERK", "ANGLE_MAX", "ATC_ANG_RLL_P", "ATC_ACCEL_R_MAX",
                  "ATC_INPUT_TC", "ATC_RAT_RLL_P", "MOT_THST_HOVER", "GUID_OPTIONS", "PILOT_TKOFF_ALT"),
}
STEPS = {"north": (0, 1.0), "east": (1, 1.0), "up": (2, -1.0), "down": (2, 1.0)}   # axis, sign


# ------------------------------------------------------------------------------------- figures --
def step_metrics(t: np.ndarray, y: np.ndarray, y0: float, y1: float) -> dict:
    """10-90 % rise time, overshoot (%), settling time into 2 % and 5 % of the step (s, measured
    from t = 0 to the last sample outside the band; NaN if still outside at the end)."""
    s = (np.asarray(y) - y0) / (y1 - y0)
    t = np.asarray(t)
    i10, i90 = np.argmax(s >= 0.1), np.argmax(s >= 0.9)
    out = {"rise_s": float(_cross(t, s, 0.9, i90) - _cross(t, s, 0.1, i10)) if s.max() >= 0.9 else math.nan,
           "overshoot_pct": float(max(0.0, s[i90:].max() - 1.0) * 100) if s.max() >= 0.9 else 0.0}
    for band in (2, 5):
        outside = np.nonzero(np.abs(s - 1) > band / 100)[0]
        last = outside[-1] if outside.size else -1
        out[f"settle{band}_s"] = math.nan if last == len(s) - 1 else float(t[last + 1] if last >= 0 else t[0])
    return out


def _cross(t, s, level, i):
    """Time s first reaches `level`, interpolated between samples i-1 and i."""
    if i == 0:
        return t[0]
    return t[i - 1] + (level - s[i - 1]) / (s[i] - s[i - 1]) * (t[i] - t[i - 1])


def _window(arr, t0, t1):
    return arr[(arr[:, 0] >= t0) & (arr[:, 0] < t1)]


def figures(trace: dict) -> dict:
    """The calibration figures of one flown profile (see the module docstring)."""
    pos, att, seg = trace["pos"], trace["att"], trace["seg"]
    names = [s.name for s in PROFILE]
    out = {}
    hover = seg[names.index("hover")]
    p = _window(pos, hover[0] + 5.0, hover[1])        # the last 15 s of the first hover
    out["hover_std_m"] = float(np.sqrt(np.mean(np.sum((p[:, 1:4] - p[:, 1:4].mean(0)) ** 2, axis=1))))
    out["hover_err_max_m"] = float(np.linalg.norm(p[:, 1:4] - hover[2:5], axis=1).max())
    truth = trace.get("truth")
    if truth is not None and len(truth):
        # estimator error: reported minus true position, on the reported samples' clock
        tr = _window(truth, hover[0], seg[-1][1])
        est = np.column_stack([np.interp(tr[:, 0], pos[:, 0], pos[:, k]) for k in (1, 2)])
        err = est - tr[:, 1:3]
        err -= err[: max(1, len(err) // 20)].mean(0)      # the frames' fixed offset (EKF origin vs truth's)
        out["estimator_err_horiz_max_m"] = float(np.hypot(err[:, 0], err[:, 1]).max())
        out["estimator_err_horiz_std_m"] = float(np.hypot(err[:, 0], err[:, 1]).std())
    for name, (axis, sign) in STEPS.items():
        s = seg[names.index(name)]
        p = _window(pos, s[0], s[1])
        y0 = seg[names.index(name) - 1][2 + axis]
        m = step_metrics(p[:, 0] - s[0], p[:, 1 + axis], y0, y0 + sign * STEP_M)
        a = _window(att, s[0], s[1])
        m["tilt_max_rad"] = float(_tilt(a).max()) if len(a) else math.nan
        out[name] = m
    if len(seg) <= names.index("ramp_hold"):
        return out          # STEP_PROFILE: no velocity step, no ramp
    s = seg[names.index("vel_step")]
    p = _window(pos, s[0], s[1])
    m = step_metrics(p[:, 0] - s[0], p[:, 4], 0.0, VEL_STEP_MPS)
    m["tilt_max_rad"] = float(_tilt(_window(att, s[0], s[1] + 3.0)).max())
    m["speed_max_mps"] = float(np.hypot(p[:, 4], p[:, 5]).max())
    out["vel_step"] = m
    s, h = seg[names.index("ramp")], seg[names.index("ramp_hold")]
    p = _window(pos, s[0] + RAMP_S / 2, s[1])         # steady ramp: the second half
    ref = s[2] + (p[:, 0] - s[0]) * s[5]
    lag = (ref - p[:, 1]) * np.sign(s[5])              # metres behind the moving target
    q = _window(pos, h[0], h[1])
    out["ramp"] = {"lag_mean_m": float(lag.mean()), "lag_max_m": float(np.abs(lag).max()),
                   "end_overshoot_m": float(max(0.0, ((q[:, 1] - h[2]) * np.sign(s[5])).max())),
                   "tilt_max_rad": float(_tilt(_window(att, s[0], h[0] + 3.0)).max())}
    return out


def _tilt(att: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip(np.cos(att[:, 1]) * np.cos(att[:, 2]), -1.0, 1.0))


# ------------------------------------------------------------------------------------- flying --
class Flight:
    """Flies PROFILE (or STEP_PROFILE) on one MAVLink vehicle. `link` has send(msg) and poll() -> list of received
    messages (advancing the vehicle: a socket wait, or stepping an in-process simulator)."""

    def __init__(self, link, kind: str, target_system: int = 1, profile: tuple[Segment, ...] = PROFILE):
        if kind not in ("px4", "ardupilot"):
            raise ValueError(f"kind must be px4 or ardupilot, got {kind!r}")
        if profile != PROFILE[:len(profile)]:
            raise ValueError("a profile is PROFILE or its start (the figures find segments by position)")
        self.link, self.kind, self.sys, self.profile = link, kind, target_system, profile
        self.t = math.nan               # vehicle time, s (latest time_boot_ms seen)
        self.pos: list[tuple] = []
        self.att: list[tuple] = []
        self.truth: list[tuple] = []
        self.home_truth = None
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}
        self.heartbeat = None
        self.sp = None                  # (mask, pos, vel) streamed at SETPOINT_HZ
        self._sp_next = -math.inf

    # --- link ------------------------------------------------------------------------------
    def pump(self) -> None:
        for m in self.link.poll():
            kind = m.get_type()
            if m.get_srcSystem() != self.sys:
                continue
            if kind == "LOCAL_POSITION_NED":
                self.t = m.time_boot_ms / 1000.0
                self.pos.append((self.t, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            elif kind == "ATTITUDE":
                self.att.append((m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw))
            elif kind == "HIL_STATE_QUATERNION":
                self._truth(m)
            elif kind == "PARAM_VALUE":
                self.params[m.param_id] = m.param_value
            elif kind == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif kind == "HEARTBEAT" and m.autopilot != mav.MAV_AUTOPILOT_INVALID:
                self.heartbeat = m
        if self.sp is not None and self.t >= self._sp_next:
            self._sp_next = self.t + 1.0 / SETPOINT_HZ
            mask, p, v = self.sp(self.t) if callable(self.sp) else self.sp
            self.link.send(mav.MAVLink_set_position_target_local_ned_message(
                int(self.t * 1000), self.sys, 1, mav.MAV_FRAME_LOCAL_NED, mask, *p, *v, 0, 0, 0, 0, 0))

    def _truth(self, m) -> None:
        """SIH's ground truth (lat/lon degE7) as north/east metres from its first sample, on the
        clock of the last LOCAL_POSITION_NED (its time_usec is 0, its alt not filled in)."""
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        if self.home_truth is None:
            self.home_truth = (lat, lon, alt)
        lat0, lon0, alt0 = self.home_truth
        r = 6378137.0
        self.truth.append((self.t, math.radians(lat - lat0) * r,
                           math.radians(lon - lon0) * r * math.cos(math.radians(lat0))))

    def wait(self, seconds: float, until=None, wall_timeout_s: float = 600.0) -> bool:
        """Run for `seconds` of vehicle time (or until until() is true); False on a wall timeout."""
        wall_end = time.monotonic() + wall_timeout_s
        while math.isnan(self.t):
            self.pump()
            if time.monotonic() > wall_end:
                return False
        end = self.t + seconds
        while self.t < end:
            self.pump()
            if until is not None and until():
                return True
            if time.monotonic() > wall_end:
                return False
        return until is None

    def command(self, command: int, *params: float, attempts: int = 60, every_s: float = 1.0) -> int:
        """COMMAND_LONG, repeated every `every_s` vehicle seconds until ACCEPTED (or attempts run out)."""
        p = list(params) + [0.0] * (7 - len(params))
        result = -1
        for _ in range(attempts):
            self.acks.pop(command, None)
            self.link.send(mav.MAVLink_command_long_message(self.sys, 1, command, 0, *p))
            self.wait(every_s, until=lambda: command in self.acks)
            result = self.acks.get(command, -1)
            if result == mav.MAV_RESULT_ACCEPTED:
                return result
            self.wait(every_s)
        return result

    def read_params(self, names) -> dict[str, float]:
        """The named parameters' values (PARAM_REQUEST_READ, a few tries each; absent ones left out).
        PX4 sends integers bytewise: they are reported as their float reading here."""
        for name in names:
            for _ in range(3):
                if name in self.params:
                    break
                self.link.send(mav.MAVLink_param_request_read_message(self.sys, 1, name.encode(), -1))
                self.wait(0.5, until=lambda: name in self.params)
        return {n: self.params[n] for n in names if n in self.params}

    def request_streams(self) -> None:
        for msg_id, hz in ((mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50), (mav.MAVLINK_MSG_ID_ATTITUDE, 50),
                           (mav.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 25)):
            self.link.send(mav.MAVLink_command_long_message(self.sys, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                            msg_id, 1e6 / hz, 0, 0, 0, 0, 0))

    # --- the profile -----------------------------------------------------------------------
    def fly(self, log=print) -> dict:
        """Take off, fly the profile, land; returns the trace (see the module docstring)."""
        self.link.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        if not self.wait(0.0, until=lambda: self.heartbeat is not None and not math.isnan(self.t),
                         wall_timeout_s=5.0):
            # ArduCopter sends only HEARTBEAT until asked; ask until position comes
            for _ in range(120):
                self.request_streams()
                self.link.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
                if self._wall_wait(1.0):
                    break
        self.request_streams()
        if not self.wait(2.0) and math.isnan(self.t):
            raise RuntimeError("no LOCAL_POSITION_NED from the vehicle")
        if self.kind == "px4":
            # EKF2's first seconds wander by metres (on a loaded host its local position has run off
            # by 100 m for a minute): start once the estimate has held still for 5 s
            self.wait(max(0.0, 25.0 - self.t))
            self.wait(120.0, until=self._estimate_settled)
        params = self.read_params(PARAMS[self.kind])
        x0, y0, z0 = self.pos[-1][1:4]
        hover = np.array([x0, y0, z0 - HOVER_ALT_M])
        log(f"position at t={self.t:.1f} s: {x0:.2f} {y0:.2f} {z0:.2f}; arming")
        hold = (MASK_POS, tuple(hover), (0.0, 0.0, 0.0))
        if self.kind == "px4":
            self.sp = hold                                  # offboard needs the stream before the mode
            self.wait(1.5)
            self.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)  # custom mode, main mode OFFBOARD
            self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, attempts=90)
        else:
            self.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)     # GUIDED
            self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, attempts=90)
            self.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, HOVER_ALT_M)
            self.wait(30.0, until=lambda: self.pos[-1][3] < z0 - HOVER_ALT_M + 0.3)
            self.sp = hold
        self.wait(30.0, until=lambda: abs(self.pos[-1][3] - hover[2]) < 0.2)
        self.wait(5.0)
        log(f"hovering at t={self.t:.1f} s; profile")
        seg = []
        profile = self.profile
        for s in profile:
            t0 = self.t
            here = np.array(self.pos[-1][1:4])
            if s.vel is not None and not s.ramp:
                p = (math.nan,) * 3
                self.sp = (MASK_VEL, (0.0, 0.0, 0.0), s.vel)
            elif s.ramp:
                start = np.array([here[0], here[1], hover[2]])
                v = np.array(s.vel)
                p = tuple(start)
                self.sp = lambda t, start=start, v=v, t0=t0: (MASK_POS_VEL, tuple(start + v * (t - t0)), tuple(v))
            else:
                if seg and profile[len(seg) - 1].vel is not None:   # hold where the velocity / ramp went
                    target = np.array([here[0], here[1], hover[2]]) if not profile[len(seg) - 1].ramp else \
                        np.array(seg[-1][2:5]) + np.array(profile[len(seg) - 1].vel) * profile[len(seg) - 1].duration_s
                else:
                    target = hover + np.array(s.offset)
                p = tuple(target)
                self.sp = (MASK_POS, p, (0.0, 0.0, 0.0))
            self._sp_next = -math.inf                         # the new setpoint goes out now
            self.pump()
            self.wait(s.duration_s)
            seg.append((t0, self.t, *p, *(s.vel or (math.nan,) * 3)))
            log(f"  {s.name}: {t0:.1f}-{self.t:.1f} s")
        self.sp = None
        self.command(mav.MAV_CMD_NAV_LAND, attempts=5)
        self.wait(40.0, until=lambda: self.pos[-1][3] > z0 - 0.2)
        # landed and disarmed (the autopilot's own landing detector): the vehicle can fly again
        self.wait(30.0, until=lambda: not self.heartbeat.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self.params_read = params
        return {"pos": np.array(self.pos), "att": np.array(self.att),
                "truth": np.array(self.truth).reshape(-1, 3), "seg": np.array(seg)}

    def _estimate_settled(self, span_s: float = 5.0, tol_m: float = 0.5) -> bool:
        recent = [p for p in self.pos[-400:] if p[0] >= self.t - span_s]
        if not recent or recent[0][0] > self.t - span_s + 0.5:
            return False
        xyz = np.array(recent)[:, 1:4]
        return bool(np.all(xyz.max(0) - xyz.min(0) < tol_m))

    def _wall_wait(self, seconds: float) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump()
            if not math.isnan(self.t):
                return True
        return False


class UdpLink:
    """A pymavlink connection (udpin:HOST:PORT) as a Flight link."""

    def __init__(self, url: str, source_system: int = 255):
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=190)

    def send(self, msg) -> None:
        self.conn.mav.send(msg)   # udpin: dropped until the vehicle's first packet gives its address

    def poll(self) -> list:
        m = self.conn.recv_match(blocking=True, timeout=0.01)
        out = []
        while m is not None:
            out.append(m)
            m = self.conn.recv_match(blocking=False)
        return out

    def close(self) -> None:
        self.conn.close()


def save(path, trace: dict, meta: dict, hz: float = 25.0) -> None:
    """Compact .npz: samples thinned to `hz`, ms, mm, mm/s and mrad as integers (plenty for these
    figures, and they compress), meta as a JSON string."""
    import json
    out = {}
    for k, v in trace.items():
        if k == "seg":
            continue
        v = np.asarray(v, dtype=float)
        if len(v):
            slot = np.floor(v[:, 0] * hz + 1e-6)
            v = v[np.r_[True, slot[1:] != slot[:-1]]]     # the first sample in each 1/hz slot
        out[k] = np.round(v * 1000).astype(np.int32)
    np.savez_compressed(path, **out, seg=trace["seg"], meta=json.dumps(meta))


def load(path) -> tuple[dict, dict]:
    import json
    with np.load(path) as z:
        trace = {k: z[k] / 1000.0 for k in ("pos", "att", "truth")}
        trace["seg"] = z["seg"]
        return trace, json.loads(str(z["meta"]))


class InProcessLink:
    """A socketless SimServer (one vehicle) as a Flight link: poll() steps it by one autopilot tick
    and returns what it sent, so a profile flies in vehicle time as fast as the CPU allows."""

    def __init__(self, persona: str = "px4", **config):
        from sim_vehicle.server import SimConfig, SimServer
        self.out: list = []
        self.sim = SimServer(SimConfig(persona=persona, **config), send=lambda i, m: self.out.append(m))
        self._enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self._dec = mav.MAVLink(None)
        self._vehicle_enc = mav.MAVLink(None, srcSystem=self.sim.config.sysid(0), srcComponent=1)
        self._steps = max(1, round(self.sim.config.physics_hz / self.sim.config.autopilot_hz))

    def send(self, msg) -> None:
        # packed and parsed, as over the wire (the autopilot reads the sender's ids from the header)
        self.sim.autopilot.handle(0, self._dec.parse_buffer(msg.pack(self._enc))[0])

    def poll(self) -> list:
        self.sim.step(self._steps, streams=True)
        out, self.out = self.out, []
        return [self._dec.parse_buffer(m.pack(self._vehicle_enc))[0] for m in out]


def mean_response(traces: list[dict], names: tuple[str, ...], hz: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, s): the mean normalised response (0 before, 1 at the target) of the named steps over
    all traces, on a common vehicle-time grid from each step's start. Averaging the runs is what
    makes a noisy vehicle's figures repeatable: PX4 SIH's estimate wanders tenths of a metre in
    hover, a 2 m step's overshoot read off one run is mostly that wander."""
    order = [s.name for s in PROFILE]
    t = np.arange(0.0, STEP_HOLD_S - 0.1, 1.0 / hz)
    curves = []
    for tr in traces:
        for name in names:
            axis, sign = STEPS[name]
            i = order.index(name)
            s = tr["seg"][i]
            p = _window(tr["pos"], s[0], s[1])
            y0 = tr["seg"][i - 1][2 + axis]
            curves.append((np.interp(t, p[:, 0] - s[0], p[:, 1 + axis]) - y0) / (sign * STEP_M))
    return t, np.mean(curves, axis=0)


def ensemble_figures(traces: list[dict]) -> dict:
    """Figures of several runs together: the horizontal (north, east) and vertical (up, down) mean
    step responses (rise, overshoot, settling into 2 %, 5 % and 10 %), and the run means of the
    hover, velocity-step and ramp figures."""
    out = {}
    for group, names in (("horizontal", ("north", "east")), ("vertical", ("up", "down"))):
        t, s = mean_response(traces, names)
        m = step_metrics(t, s, 0.0, 1.0)
        outside = np.nonzero(np.abs(s - 1) > 0.10)[0]
        m["settle10_s"] = math.nan if outside.size and outside[-1] == len(s) - 1 else \
            float(t[outside[-1] + 1] if outside.size else t[0])
        out[group] = m
    figs = [figures(tr) for tr in traces]
    for key in ("hover_std_m", "hover_err_max_m"):
        out[key] = float(np.mean([f[key] for f in figs]))
    if all("ramp" in f for f in figs):
        out["vel_step"] = {k: float(np.mean([f["vel_step"][k] for f in figs])) for k in ("tilt_max_rad", "speed_max_mps")}
        out["ramp"] = {k: float(np.mean([f["ramp"][k] for f in figs])) for k in ("lag_mean_m", "end_overshoot_m",
                                                                                 "tilt_max_rad")}
    return out


# ------------------------------------------------------------------------------ comparing ------
SITL_KIND = {"px4": "px4", "ardupilot": "arducopter"}   # persona -> the real SITL it is calibrated on
STEP_TOLERANCE = 0.20    # the bound on rise, overshoot and settling
FLIGHT_TOLERANCE = 0.25  # and on the triangle flight's figures
# PX4's estimate wanders ~0.2 m in hover (EKF2 on SIH's GNSS): neither the real one nor its model
# stays within 2 % or 5 % of a 2 m step, so its settling is read at 10 %; and an overshoot of 0-2.5 %
# (5 cm) is as good as none against that wander. ArduCopter's hovers within millimetres.
SETTLE = {"px4": "settle10_s", "ardupilot": "settle2_s"}
OVERSHOOT_FLOOR_PCT = {"px4": 2.5, "ardupilot": 1.0}
TRIANGLE_FIGURES = ("settle_time_s", "formation_error_max_m", "max_tilt_rad", "max_speed_mps")
# Where the real SITLs' instances stand: start-px4 puts them 5.5 m apart eastwards, start-arducopter 5 m.
SITL_ROW_M = {"px4": 5.5, "ardupilot": 5.0}


def known_step_gap(persona: str, group: str, off: dict) -> str | None:
    """What step_differences found, when it is only a known gap (an expected failure, with the
    numbers); None otherwise."""
    if persona == "px4" and group == "horizontal" and set(off) <= {"settle10_s", "overshoot_pct"}:
        # Three runs' settling into 10 % of a 2 m step is PX4 SIH's estimate wandering 0.2-0.5 m:
        # the px4-sih model alone reads 4.4 s (seeds 0-2) against the stored real runs' 2.7 s, and
        # passes with seeds 3-5 (the conformance tier flies six). Its overshoot flown as a
        # sim-vehicle process over UDP read 11.9-13.5 % in four live runs, in-process 9.5 % (six
        # seeds), the real ones 6-8.5 %: not understood yet.
        return f"PX4 step overshoot/settling of three runs (sim, real): {off}"
    if persona == "px4" and group == "vertical" and set(off) <= {"rise_s", "settle10_s", "settle2_s"}:
        # PX4 SIH's 2 m vertical steps rise in 1.6-7.4 s from run to run (stored quiet runs; 3.3-5.4 s
        # in one quiet CI run): its slow climb (see known_flight_gap), not understood, not modelled
        return f"PX4 SIH's vertical steps not reproduced (sim, real): {off}"
    return None


def known_flight_gap(persona: str, off: dict) -> str | None:
    """What flight_differences found, when it is only a gap between a model and its real SITL that
    is known and not closed yet (an expected failure, with the numbers); None otherwise."""
    if persona == "ardupilot" and set(off) == {"formation_error_max_m"}:
        # ArduCopter SITL's vehicles drift apart 0.13-0.17 m during the flight, the model's stay
        # within a few centimetres (what the real ones do differently is not known yet)
        return f"ArduCopter formation error (sim, real): {off['formation_error_max_m']}"
    if persona == "px4" and off and set(off) <= {"max_speed_mps", "max_tilt_rad", "formation_error_max_m"}:
        # With its drag fed forward PX4 SIH still climbs at 3-4 m/s where the setpoints ask 4.8
        # (its vertical velocity falls back even with the reference 2 m above it: not understood
        # yet) and tilts 0.27-0.35 rad in that climb; the model follows the climb at 5 m/s. Its
        # formation error (0.52-0.53 m in the last two runs, the model's 0.39) is that climb's and
        # its estimate's.
        return f"PX4 SIH's climb not reproduced (sim, real): {off}"
    return None


def fly_triangle_like_the_sitl(persona: str, out):
    """The triangle flown on the persona's calibrated model as `formation fly` flies the real SITL
    (tests/data/record_sitl_traces.py): three sim-vehicles standing in the SITL scripts' row,
    assembled onto the start slots 5 m up, then the mission, over UDP at speedup 1 (the links'
    timing is part of the figures). `formation run` instead starts them on the slots, on the
    ground: a longer climb, another flight. The finished `formation` process."""
    from simproc import TRIANGLE, formation, start_sim
    row = [a for k in range(3) for a in ("--spawn", f"{k * SITL_ROW_M[persona]:g},0,0")]
    with start_sim(count=3, persona=persona, speedup=1.0, airframe=None, extra=row) as sim:
        endpoints = [a for k in range(3) for a in ("--endpoint", f"udpin:127.0.0.1:{sim.base_port + k}")]
        return formation("fly", TRIANGLE, "--out", out, "--no-plots", *endpoints)


def within(sim: float, real: float, rel: float, floor: float = 0.0) -> bool:
    return abs(sim - real) <= max(rel * abs(real), floor)


def step_differences(sim: dict, real: dict, persona: str, noise: dict | None = None) -> dict:
    """{figure: (sim, real)} of one ensemble_figures group (horizontal / vertical) outside
    STEP_TOLERANCE: rise, overshoot and the persona's settling band; `noise` (figure -> m, s or %)
    widens a figure's bound where the ensembles' own uncertainty is larger (step_noise)."""
    checks = (("rise_s", 0.0), ("overshoot_pct", OVERSHOOT_FLOOR_PCT[persona]), (SETTLE[persona], 0.0))
    noise = noise or {}
    return {key: (round(sim[key], 3), round(real[key], 3)) for key, floor in checks
            if not within(sim[key], real[key], STEP_TOLERANCE, max(floor, noise.get(key, 0.0)))}


def step_noise(real_runs: list[dict], sim_runs: list[dict], group: str) -> dict:
    """{figure: 2 standard errors of the difference of the two ensembles' means}, from each run's
    own figures (ensemble_figures([run])[group]; runs that never settle left out, none where fewer
    than two remain). Three PX4 SIH runs flown together differ by more than the tolerance (2 m step
    rise 1.8-2.3 s, overshoot 3-9 %, measured quiet): a smaller difference of means is not a model's."""
    out = {}
    per_run = [[ensemble_figures([tr])[group] for tr in runs] for runs in (real_runs, sim_runs)]
    for key in ("rise_s", "overshoot_pct", "settle2_s", "settle10_s"):
        var = 0.0
        for figs in per_run:
            vals = np.array([f[key] for f in figs], dtype=float)
            vals = vals[np.isfinite(vals)]
            if len(vals) < 2:
                var = math.nan
                break
            var += vals.var(ddof=1) / len(vals)
        if math.isfinite(var):
            out[key] = 2.0 * math.sqrt(var)
    return out


def flight_differences(sim: dict, real: dict) -> dict:
    """{figure: (sim, real)} of two flight reports' TRIANGLE_FIGURES outside FLIGHT_TOLERANCE."""
    return {k: (round(sim[k], 3), round(real[k], 3)) for k in TRIANGLE_FIGURES
            if not within(sim[k], real[k], FLIGHT_TOLERANCE)}

"""Rebuild a flight from its tlog: the trajectory every live report and `formation replay` use.

A live UDP run computes its report from this same reconstruction of the received telemetry (not
from an in-memory copy), so `formation replay flight.tlog` reproduces the live metrics exactly, and
a tlog cut short by a crash replays up to its last complete message.

Sampling rule: at each coordinator tick t_k = k / rate_hz of mission time, a vehicle's state is its
LOCAL_POSITION_NED (and ATTITUDE) interpolated linearly to its own clock (time_boot_ms) t0_i + t_k,
where t0_i is that vehicle's clock at mission start. Each vehicle samples on its own ticks, so taking
the latest sample instead would skew simultaneous positions by up to one telemetry period times the
speed (10 cm at 5 m/s and 50 Hz, more on a lossy link) and show it as formation error. Across a gap
longer than INTERP_MAX_GAP_S, and after the last sample, the latest sample is held. The live
coordinator samples its telemetry by the same rule (bridge.stats.SampleRing.at). Positions are moved into the common
ENU frame with each vehicle's local origin (``origins_enu``).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bridge.fleet import origin_from_global
from bridge.stats import INTERP_MAX_GAP_S
from bridge.tlog import direction_of, read_tlog
from contracts.clockmap import ClockMap
from contracts.frames import ned_to_enu
from mission.app.report import write_json_atomic
from mission.method.trajectory import FormationSegment, Trajectory

# A vehicle whose newest sample is older than this (mission time) is not counted as flying.
STALE_S = 1.0


@dataclass(frozen=True)
class FlightMeta:
    """Sidecar of a tlog (flight.json): what is needed to turn raw telemetry back into the mission."""
    config: str
    overrides: dict
    sysids: list[int]
    origins_enu: list[list[float]]          # (N, 3) local origin of each vehicle in the common frame
    t0_boot_s: list[float]                  # each vehicle's own clock at mission start, s
    rate_hz: float
    offsets: list[list[float]]              # (N, 3) formation slot of each vehicle (after assembly)
    t_end_s: float | None = None            # mission time the flight ended (None: crashed mid-flight)
    events: list[dict] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    segments: list[dict] = field(default_factory=list)   # FormationSegment.as_dict() per change
    # per vehicle, its clock's re-anchorings [[mission t, total offset s], ...] (contracts.clockmap)
    clock_steps: list[list[list[float]]] = field(default_factory=list)

    def clock_map(self, i: int) -> ClockMap:
        steps = self.clock_steps[i] if i < len(self.clock_steps) else []
        return ClockMap(float(self.t0_boot_s[i]), [(float(t), float(off)) for t, off in steps])

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, asdict(self))

    @classmethod
    def load(cls, path: str | Path) -> "FlightMeta":
        data = json.loads(Path(path).read_text())
        return cls(**data)


def meta_path_for(tlog: str | Path) -> Path:
    return Path(tlog).with_suffix(".json")


@dataclass
class _Series:
    t: list = field(default_factory=list)
    v: list = field(default_factory=list)

    def arrays(self):
        """Sorted by the vehicle's clock: a jittery link delivers samples out of order."""
        t = np.asarray(self.t, dtype=float)
        order = np.argsort(t, kind="stable")
        return t[order], np.asarray(self.v, dtype=float)[order]


def read_telemetry(tlog: str | Path, sysids: list[int]) -> dict:
    """Per vehicle: LOCAL_POSITION_NED (t, [x y z vx vy vz]), ATTITUDE (t, [roll pitch]) and
    GLOBAL_POSITION_INT (t, [lat lon alt]) in the vehicle's clock."""
    index = {s: k for k, s in enumerate(sysids)}
    local = [_Series() for _ in sysids]
    att = [_Series() for _ in sysids]
    glob = [_Series() for _ in sysids]
    for rec in read_tlog(tlog, types={"LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"}):
        msg = rec.msg
        if direction_of(msg) != "in":
            continue
        k = index.get(msg.get_srcSystem())
        if k is None:
            continue
        tb = msg.time_boot_ms * 1e-3
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            local[k].t.append(tb)
            local[k].v.append((msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "ATTITUDE":
            att[k].t.append(tb)
            att[k].v.append((msg.roll, msg.pitch))
        else:
            glob[k].t.append(tb)
            glob[k].v.append((msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))
    return {"local": [s.arrays() for s in local], "attitude": [s.arrays() for s in att],
            "global": [s.arrays() for s in glob]}


def origins_from_global(telemetry: dict, home: tuple[float, float, float]) -> np.ndarray:
    """Local origins in the common ENU frame (centred on ``home``) from each vehicle's first
    GLOBAL_POSITION_INT and the LOCAL_POSITION_NED next to it - for logs without a sidecar."""
    origins = np.full((len(telemetry["local"]), 3), np.nan)
    for i, ((tl, vl), (tg, vg)) in enumerate(zip(telemetry["local"], telemetry["global"])):
        if len(tl) and len(tg):
            j = min(int(np.searchsorted(tl, tg[0])), len(tl) - 1)
            origins[i] = origin_from_global(home, vg[0], vl[j, :3])
    return origins


def _sample(t_series: np.ndarray, values: np.ndarray, t_query: np.ndarray, width: int):
    """Values at each query time (see the sampling rule above); NaN before the first sample; also
    the age of the latest sample at or before each query time."""
    if len(t_series) == 0:
        return np.full((len(t_query), width), np.nan), np.full(len(t_query), np.inf)
    # 1 us slack: clocks are whole milliseconds and tick times are sums of floats
    idx = np.searchsorted(t_series, t_query + 1e-6, side="right") - 1
    ok = idx >= 0
    lo = np.maximum(idx, 0)
    hi = np.minimum(lo + 1, len(t_series) - 1)
    gap = t_series[hi] - t_series[lo]
    bridged = ok & (hi > lo) & (gap > 0.0) & (gap <= INTERP_MAX_GAP_S)
    w = np.where(bridged, (t_query - t_series[lo]) / np.where(gap > 0.0, gap, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    out = np.full((len(t_query), width), np.nan)
    out[ok] = ((1.0 - w) * values[lo] + w * values[hi])[ok]
    age = np.where(ok, t_query - t_series[lo], np.inf)
    return out, age


def trajectory_from_telemetry(telemetry: dict, meta: FlightMeta) -> Trajectory:
    n = len(meta.sysids)
    origins = np.asarray(meta.origins_enu, dtype=float).reshape(n, 3)
    t_end = meta.t_end_s
    if t_end is None:  # crashed mid-flight: as far as any vehicle's telemetry reaches
        ends = [float(meta.clock_map(i).mission(tl[-1])) for i, (tl, _) in enumerate(telemetry["local"]) if len(tl)]
        t_end = max(ends) if ends else 0.0
    ticks = np.arange(int(np.floor(t_end * meta.rate_hz + 1e-6)) + 1) / meta.rate_hz
    pos = np.full((len(ticks), n, 3), np.nan)
    vel = np.full((len(ticks), n, 3), np.nan)
    tilt = np.full((len(ticks), n), np.nan)
    active = np.zeros((len(ticks), n), dtype=bool)
    for i in range(n):  # per vehicle, but each is one vectorised pass over its whole log
        (tl, vl), (ta, va) = telemetry["local"][i], telemetry["attitude"][i]
        q = meta.clock_map(i).clock(ticks)
        loc, age = _sample(tl, vl, q, 6)
        rp, _ = _sample(ta, va, q, 2)
        pos[:, i] = ned_to_enu(loc[:, :3]) + origins[i]
        vel[:, i] = ned_to_enu(loc[:, 3:])
        tilt[:, i] = np.arccos(np.clip(np.cos(rp[:, 0]) * np.cos(rp[:, 1]), -1.0, 1.0))
        active[:, i] = age <= STALE_S
    for ev in meta.events:
        if ev.get("event") == "dropped" and 0 <= ev.get("vehicle", -1) < n:
            active[ticks >= ev["t"], ev["vehicle"]] = False
    ok = np.isfinite(pos).all(axis=2) & np.isfinite(tilt)
    active &= ok
    # Metrics skip inactive rows; keep the arrays finite for the plots.
    pos = np.where(ok[..., None], pos, np.nan)
    return Trajectory(t=ticks, pos=pos, vel=np.nan_to_num(vel), tilt=np.nan_to_num(tilt), active=active,
                      step_ms=np.asarray(meta.step_ms, dtype=float), events=tuple(meta.events),
                      segments=tuple(FormationSegment.from_dict(d) for d in meta.segments))


def trajectory_from_tlog(tlog: str | Path, meta: FlightMeta) -> Trajectory:
    return trajectory_from_telemetry(read_telemetry(tlog, meta.sysids), meta)


def meta_from_log(tlog: str | Path, config: str, home: tuple[float, float, float], rate_hz: float,
                  offsets: np.ndarray) -> FlightMeta:
    """A sidecar for a log that has none (e.g. recorded by QGroundControl): vehicles are the
    system ids that sent LOCAL_POSITION_NED, mission time starts at each one's first sample, and
    frames are aligned from GLOBAL_POSITION_INT about ``home``."""
    sysids = sorted({rec.msg.get_srcSystem() for rec in read_tlog(tlog, types={"LOCAL_POSITION_NED"})
                     if direction_of(rec.msg) == "in"})
    if not sysids:
        raise ValueError(f"{tlog}: no LOCAL_POSITION_NED from any vehicle in this log")
    telemetry = read_telemetry(tlog, sysids)
    return FlightMeta(config=config, overrides={}, sysids=sysids,
                      origins_enu=origins_from_global(telemetry, home).tolist(),
                      t0_boot_s=[float(tl[0]) if len(tl) else 0.0 for tl, _ in telemetry["local"]],
                      rate_hz=rate_hz, offsets=np.asarray(offsets).tolist(), t_end_s=None)


def stream_log(tlog: str | Path, url: str, rate: float, stop_after_s: float | None = None) -> int:
    """Re-send a log's frames to a ground station (QGroundControl, MAVProxy) at ``rate`` x speed,
    keeping the recorded spacing; returns the number of frames sent."""
    from pymavlink import mavutil

    if not rate > 0:
        raise ValueError(f"--rate: must be > 0 (got {rate!r})")
    out = mavutil.mavlink_connection(url)
    sent = 0
    t_log0 = wall0 = None
    try:
        for rec in read_tlog(tlog):
            if direction_of(rec.msg) != "in":
                continue  # a ground station wants the vehicles' side of the conversation
            if t_log0 is None:
                t_log0, wall0 = rec.t, time.monotonic()
            due = wall0 + (rec.t - t_log0) / rate
            if stop_after_s is not None and rec.t - t_log0 > stop_after_s:
                break
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # wall-clock pacing is the point of streaming a log
            out.write(rec.msg.get_msgbuf())
            sent += 1
    finally:
        out.close()
    return sent

"""Telemetry stream schedules, one table per link kind, for the whole fleet.

A real autopilot schedules its streams per MAVLink instance: PX4 runs one `mavlink` instance per
link, each in its mode with that mode's stream set (mavlink_main.cpp configure_streams_to_default),
ArduPilot one GCS_MAVLINK per serial port with its own SRn_* rates. A SET_MESSAGE_INTERVAL or
REQUEST_DATA_STREAM changes the link it came in on only. Here link kind k (0: the API/offboard
link every vehicle has, then the persona's ground-station link) is one `StreamTable`: a row per
vehicle, a column per stream, in sim time.

A row whose link has nobody on the other end (a TCP port without a client) is switched off with
`close` (all its streams due at +inf), so a fleet without extra clients does no per-message work
for them: `pump` returns at the first comparison.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

# Onboard/API link defaults, close to PX4 SITL's onboard link (what sim-vehicle always sent).
ONBOARD_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 2.0, "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 50.0, "ATTITUDE_QUATERNION": 10.0, "GLOBAL_POSITION_INT": 10.0, "GPS_RAW_INT": 2.0,
    "BATTERY_STATUS": 1.0, "HOME_POSITION": 0.5, "VFR_HUD": 4.0, "MISSION_CURRENT": 1.0,
}
STREAM_NAMES = tuple(ONBOARD_RATES_HZ)
STREAM_IDS = {name: getattr(mav, "MAVLINK_MSG_ID_" + name) for name in STREAM_NAMES}
# PX4's "normal" mode (its GCS link), configure_streams_to_default MAVLINK_MODE_NORMAL, for the
# streams simulated here (HEARTBEAT is 1 Hz on every PX4 link). GPS_RAW_INT 5 Hz as measured on
# PX4 SITL (main 2024-06, ../shared/sitl; older releases: 1 Hz). PX4 SITL's px4-rc.mavlink also
# raises LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE and ATTITUDE_QUATERNION to 50 Hz on
# that link; `sim-vehicle --gcs-rate NAME=50` does the same (about 5x the normal set's traffic).
PX4_NORMAL_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "LOCAL_POSITION_NED": 1.0,
    "ATTITUDE": 15.0, "ATTITUDE_QUATERNION": 10.0, "GLOBAL_POSITION_INT": 5.0, "GPS_RAW_INT": 5.0,
    "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5, "VFR_HUD": 4.0,
}
# ArduPilot: a serial port's SRn_* rates are 0 until a ground station asks; HEARTBEAT always goes.
HEARTBEAT_ONLY_HZ = {"HEARTBEAT": 1.0}


@dataclass(frozen=True)
class StreamSet:
    """A link kind's default stream rates in Hz of sim time (streams not named: off)."""
    name: str
    rates_hz: tuple[tuple[str, float], ...]

    @classmethod
    def of(cls, name: str, rates_hz: Mapping[str, float]) -> "StreamSet":
        return cls(name, tuple(rates_hz.items()))

    def __post_init__(self):
        for stream, hz in self.rates_hz:
            if stream not in STREAM_IDS:
                raise ValueError(f"{self.name}: {stream!r} is not a stream ({', '.join(STREAM_NAMES)})")
            if not hz >= 0:
                raise ValueError(f"{self.name}: {stream} rate {hz!r} must be >= 0 Hz")

    def intervals(self) -> np.ndarray:
        """(streams,) interval in s per STREAM_NAMES column, inf where off."""
        rates = dict(self.rates_hz)
        return np.array([1.0 / rates[s] if rates.get(s, 0.0) > 0 else np.inf for s in STREAM_NAMES])


class StreamTable:
    """Interval and next due time (sim s) per (vehicle, stream) of one link kind."""

    def __init__(self, n: int, defaults: StreamSet, offset_s: np.ndarray, open_rows: bool = True):
        self.defaults = defaults
        self._default_interval = defaults.intervals()
        self._offset = np.asarray(offset_s, dtype=float).reshape(n)   # stagger, so a fleet does not burst together
        self.interval = np.tile(self._default_interval, (n, 1))
        self.next_due = np.full((n, len(STREAM_NAMES)), np.inf)
        if open_rows:
            self.next_due[:] = self._offset[:, None]
        self.earliest = self.next_due.min()

    def set_rate(self, i: int, name: str, hz: float | None, t: float) -> None:
        """Vehicle i's stream `name` at hz (None: this link's default, 0: off), from sim time t."""
        k = STREAM_NAMES.index(name)
        self.interval[i, k] = self._default_interval[k] if hz is None else (1.0 / hz if hz > 0 else np.inf)
        self.next_due[i, k] = t if np.isfinite(self.interval[i, k]) else np.inf
        self.earliest = min(self.earliest, self.next_due[i, k])

    def open(self, i: int, t: float) -> None:
        """A client came on vehicle i's link: its default streams from t (what a fresh port sends)."""
        self.interval[i] = self._default_interval
        self.next_due[i] = np.where(np.isfinite(self._default_interval), t + self._offset[i], np.inf)
        self.earliest = min(self.earliest, self.next_due[i].min())

    def close(self, i: int) -> None:
        """Vehicle i's link has nobody on the other end: nothing to send (and no work) for it."""
        self.next_due[i] = np.inf
        self.earliest = self.next_due.min()

    def pump(self, t: float, build: Callable[[int, str], object], send: Callable[[int, object], None]) -> None:
        """send(i, build(i, stream name)) for every stream due at sim time t, in vehicle order."""
        if t < self.earliest:
            return
        rows, cols = np.nonzero(self.next_due <= t)
        nxt = self.next_due[rows, cols] + self.interval[rows, cols]
        self.next_due[rows, cols] = np.where(nxt > t, nxt, t + self.interval[rows, cols])   # no catch-up bursts
        self.earliest = self.next_due.min()
        for i, k in zip(rows.tolist(), cols.tolist()):
            send(i, build(i, STREAM_NAMES[k]))

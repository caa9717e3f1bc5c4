"""What a link measures: telemetry history searchable by vehicle clock (SampleRing, sample_from),
the vehicle's clock against wall time (ClockRate), how long the vehicle takes to answer
(RoundTrip), frames lost by sequence number (SeqLossCounter) and the link's counters (LinkStats).

Plain data structures, no I/O and no locking: a link holds them under its own lock.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from contracts.frames import ned_to_enu

# Samples further apart than this are not interpolated between (a gap in the telemetry).
INTERP_MAX_GAP_S = 1.0
# Longest (wall s) the measured round trip and its back-off may make one attempt wait (RoundTrip).
MAX_ROUND_TRIP_S = 3.0
HISTORY = 4096  # samples kept per vehicle (80 s at 50 Hz): a coordinator lagging its vehicles still finds its instant


class SampleRing:
    """The last `size` samples (vehicle clock, values...) in a numpy ring, searchable by clock.

    Clocks are kept non-decreasing: a sample older than the newest (a reordered datagram) is
    dropped, and a clock that jumps back by more than 1 s (a reboot) restarts the ring.
    """

    def __init__(self, width: int, size: int = HISTORY):
        self._buf = np.full((size, width + 1), np.nan)
        self._n = 0
        self.dropped = 0

    def append(self, clock: float, values) -> None:
        size = len(self._buf)
        if self._n:
            newest = self._buf[(self._n - 1) % size, 0]
            if clock < newest - 1.0:
                self._n = 0            # reboot: the old clock means nothing any more
            elif clock < newest:
                self.dropped += 1
                return
        row = self._buf[self._n % size]
        row[0] = clock
        row[1:] = values
        self._n += 1

    def at(self, clock: float) -> np.ndarray | None:
        """The row at ``clock``: interpolated linearly between the rows around it when they are at
        most INTERP_MAX_GAP_S apart, else the latest row at or before it (1 us slack); None before
        the first. Each vehicle samples on its own ticks: the latest sample alone would skew the
        positions of simultaneous vehicles by up to a telemetry period times their speed. The tlog
        replay uses the same rule (mission.app.replay); it also sorts in the reordered samples this
        ring drops, so on a reordering link the report sees slightly more than the coordinator."""
        size, n, lim = len(self._buf), self._n, clock + 1e-6
        if n == 0:
            return None
        if n <= size:
            k = int(np.searchsorted(self._buf[:n, 0], lim, side="right")) - 1
            if k < 0:
                return None
        else:
            w = n % size               # oldest row; [0, w) holds the newest ones
            if w and self._buf[0, 0] <= lim:
                k = int(np.searchsorted(self._buf[:w, 0], lim, side="right")) - 1
            else:
                k = int(np.searchsorted(self._buf[w:, 0], lim, side="right")) - 1
                if k < 0:
                    return None
                k += w
        row = self._buf[k].copy()
        if k == (n - 1) % size:
            return row                 # the newest sample: nothing after it yet
        nxt = self._buf[(k + 1) % size]
        gap = nxt[0] - row[0]
        if 0.0 < gap <= INTERP_MAX_GAP_S:
            w_next = min(max((clock - row[0]) / gap, 0.0), 1.0)
            row = row + w_next * (nxt - row)
        return row


def sample_from(pos_hist: SampleRing, att_hist: SampleRing, clock_s: float):
    """(pos_enu, vel_enu, tilt, sample clock) at clock_s from a link's two rings."""
    pos = pos_hist.at(clock_s)
    if pos is None:
        return np.full(3, np.nan), np.full(3, np.nan), math.nan, math.nan
    att = att_hist.at(clock_s)
    return ned_to_enu(pos[1:4]), ned_to_enu(pos[4:7]), (float(att[1]) if att is not None else math.nan), float(pos[0])


class ClockRate:
    """A vehicle's clock against wall time: its rate (vehicle s per wall s, the sim speedup; 1 for
    a real vehicle), measured over >= 2 s windows, and two estimates of its value now.

    ``estimate`` extrapolates the latest message: never ahead of the vehicle, even when a
    simulator runs behind its schedule (latency compensation leads setpoints by it).

    ``estimate_fastest`` extrapolates the message that came through fastest in the last
    ``window_s`` of wall time (the largest clock - rate * arrival). On a jittery link the latest
    message is late by a random amount, so vehicles that share one clock (one sim process) get
    estimates up to the jitter apart from ``estimate``, and a mission clock started from those
    flies them that far apart in time (50 +/- 20 ms of jitter: 0.19 m of formation error at
    5 m/s); the fastest frame is nearly the same for all of them. It runs ahead of a simulator
    behind its schedule, so it only aligns mission time (LinkFleet.start_clock). A message later
    than the fastest by more than ``stall_s`` (wall) means the clock fell back (a simulator
    re-basing after a stall: sim_vehicle.server.MAX_LAG_S): the window restarts from it."""

    def __init__(self, window_s: float = 0.5, stall_s: float = 0.1):
        self.rate = 1.0
        self.window_s, self.stall_s = window_s, stall_s
        self._anchor = (math.nan, math.nan)      # (wall, clock) where the rate window starts
        self._last = (math.nan, math.nan)        # (wall, clock) of the latest message
        self._fastest: deque = deque()           # (wall, clock, key) with decreasing key

    def restart(self, now: float, clock: float) -> None:
        self._anchor = (now, clock)
        self._fastest.clear()

    def update(self, now: float, clock: float) -> None:
        self._last = (now, clock)
        wall0, clock0 = self._anchor
        if not math.isfinite(wall0):
            self._anchor = (now, clock)
        elif now - wall0 >= 2.0:
            rate = (clock - clock0) / (now - wall0)
            if rate > 0:
                new_rate = max(1.0, rate)   # never resend slower than keepalive_hz
                if new_rate != self.rate:   # keys depend on the rate
                    self._fastest = deque((w, c, c - new_rate * w) for w, c, _ in self._fastest)
                self.rate = new_rate
            self._anchor = (now, clock)
        key = clock - self.rate * now
        q = self._fastest
        while q and now - q[0][0] > self.window_s:
            q.popleft()
        if q and q[0][2] - key > self.stall_s * self.rate:
            q.clear()
        while q and q[-1][2] <= key:
            q.pop()
        q.append((now, clock, key))

    def estimate(self, now: float) -> float:
        wall, clock = self._last
        return clock + (now - wall) * self.rate

    def estimate_fastest(self, now: float) -> float:
        if not self._fastest:
            return math.nan
        return self._fastest[0][2] + self.rate * now


class RoundTrip:
    """How long this vehicle takes to answer, measured as TCP measures it (RFC 6298): a smoothed
    round trip and its deviation from answers to requests sent once (Karn: an answer after a resend
    may belong to either copy), and a back-off that doubles the wait after each unanswered attempt
    and holds until the next clean sample.

    Why: an answer's wall time is not the vehicle's clock. PX4's MAVLink receiver handles what it
    gets in order and hands every SET_MESSAGE_INTERVAL to its main loop, waiting for it
    (Mavlink::configure_stream_threadsafe), and a coordinator short of CPU reads its socket late:
    on a loaded 2-core host (3 PX4 SITL at speed factor 3) answers were seen 0.2-7 s after their
    request, where 1 s of vehicle time at the measured clock rate allowed 0.35 s. Every resend
    that early is one more request queued on both sides, and the PARAM_REQUEST_READs behind them
    timed out through all 8 attempts."""

    def __init__(self):
        self.srtt = math.nan
        self.rttvar = math.nan
        self.backoff = 1.0
        self.samples = 0

    def sample(self, rtt: float) -> None:
        if not (math.isfinite(rtt) and rtt >= 0):
            return
        if self.samples == 0:
            self.srtt, self.rttvar = rtt, rtt / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
            self.srtt = 0.875 * self.srtt + 0.125 * rtt
        self.samples += 1
        self.backoff = 1.0

    def timed_out(self) -> None:
        self.backoff = min(2.0 * self.backoff, 64.0)

    def answered_resend(self, rtt: float) -> None:
        """An answer rtt s after a resend. Karn: no sample (it may answer an earlier copy). But
        one within the measured round trip (srtt + 4 rttvar) says the copies before were most
        likely lost, not slow: the back-off is halved. Without this a lossy link (20 % each way)
        held it at MAX_ROUND_TRIP_S, 3 s lost per dropped command, and three vehicles needed
        8-30+ s for their stream settings; an answer that was in fact late (a busy vehicle) still
        leaves the back-off doubled by the timeout before it."""
        if self.samples and math.isfinite(rtt) and 0 <= rtt <= self.srtt + 4.0 * self.rttvar:
            self.backoff = max(1.0, 0.5 * self.backoff)

    def timeout(self, floor_s: float) -> float:
        """The wall time one attempt waits: at least floor_s (the vehicle-time rule), at least the
        measured round trip plus four deviations, times the back-off, at most MAX_ROUND_TRIP_S
        (never below floor_s)."""
        rto = max(floor_s, self.srtt + 4.0 * self.rttvar) if self.samples else floor_s
        return max(floor_s, min(rto * self.backoff, MAX_ROUND_TRIP_S))


class SeqLossCounter:
    """Frames lost on a link, from the MAVLink sequence number of each sending component. A frame
    behind the last one (a jittery link reorders) is a late arrival of one counted lost when it
    was skipped: it is taken back, and the sequence goes on from the newest frame."""

    def __init__(self):
        self.lost = 0
        self._last: dict = {}

    def count(self, source, seq: int) -> None:
        last = self._last.get(source)
        if last is None:
            self._last[source] = seq
            return
        gap = (seq - last - 1) % 256
        if gap == 255:
            return                      # a duplicate of the newest frame
        if gap < 128:
            self.lost += gap
            self._last[source] = seq
        elif self.lost > 0:
            self.lost -= 1


@dataclass
class LinkStats:
    received: int = 0
    lost: int = 0                 # by sequence-number gaps
    bad: int = 0                  # bad CRC / parse errors / bad signature attributed to this vehicle
    sent: int = 0
    setpoints: int = 0
    keepalives: int = 0
    command_retries: int = 0
    command_failures: int = 0
    max_setpoint_gap_s: float = 0.0   # wall gap between consecutive send_setpoint calls

    def as_dict(self) -> dict:
        return dict(self.__dict__)


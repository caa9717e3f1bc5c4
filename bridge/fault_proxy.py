"""A UDP fault proxy: sits between a ground station and vehicles and makes the link bad on purpose.

Each *route* relays one UDP conversation: datagrams arriving on ``listen_port`` (from the vehicle
side) are forwarded to ``forward`` (the ground-station side) from a dedicated upstream socket, and
whatever comes back to that upstream socket is returned to the last vehicle-side sender. That is
exactly the shape of a PX4-style link (vehicle sends to the GCS port, the GCS answers the address
it heard from), so putting the proxy in the path needs only the vehicle's target port changed.

Both directions are impaired independently with set probabilities: loss, latency, jitter,
duplication and reordering (a reordered datagram is held back by an extra delay), plus scheduled
outages (100 % loss windows). Delays are wall-clock seconds divided by ``time_scale`` so that a
simulator running at speedup K sees the configured latency in *its* time.

Outage windows are seconds after the proxy started *on the vehicles' clock*: the proxy reads
time_boot_ms from the vehicle-side datagrams it relays (LOCAL_POSITION_NED, ATTITUDE, ...; the
first route heard from is the reference) and extrapolates the last one by wall time x
time_scale. A simulator that falls behind its speedup (a loaded machine) therefore still sees
a 3 s outage last 3 s of its time; wall time x time_scale alone made it shorter (2.3 s measured
on 2 busy cores) and put it earlier in the flight.
"""
from __future__ import annotations

import heapq
import itertools
import random
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass, field


# MAVLink messages whose payload starts with uint32 time_boot_ms (the vehicle's clock, ms)
_CLOCK_MSGIDS = frozenset({30, 31, 32, 33, 230, 245})  # ATTITUDE(_QUATERNION), LOCAL/GLOBAL_POSITION, ...


def vehicle_clock_s(data: bytes) -> float | None:
    """time_boot_ms (as seconds) of the first MAVLink frame in a datagram if it carries one."""
    if len(data) >= 14 and data[0] == 0xFD:               # v2: 10-byte header
        msgid = data[7] | data[8] << 8 | data[9] << 16
        off, plen = 10, data[1]
    elif len(data) >= 10 and data[0] == 0xFE:             # v1: 6-byte header
        msgid, off, plen = data[5], 6, data[1]
    else:
        return None
    if msgid not in _CLOCK_MSGIDS or plen < 4 or len(data) < off + 4:
        return None
    return struct.unpack_from("<I", data, off)[0] * 1e-3


@dataclass(frozen=True)
class Impairment:
    loss: float = 0.0              # probability a datagram is dropped
    latency_s: float = 0.0         # one-way delay
    jitter_s: float = 0.0          # uniform +/- jitter added to the delay
    duplicate: float = 0.0         # probability a datagram is sent twice
    reorder: float = 0.0           # probability a datagram is held back by reorder_delay_s extra
    reorder_delay_s: float = 0.05
    outages: tuple[tuple[float, float], ...] = ()   # (start_s, duration_s) after proxy start: drop all

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}: must be a probability in [0, 1] (got {p!r})")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name}: must be >= 0 (got {getattr(self, name)!r})")
        if self.jitter_s > self.latency_s + 1e-12 and self.latency_s > 0:
            raise ValueError(f"jitter_s: must not exceed latency_s (got {self.jitter_s!r} > {self.latency_s!r})")


@dataclass(frozen=True)
class Route:
    listen_port: int                       # vehicle side: vehicles send here
    forward: tuple[str, int]               # ground-station side: where their datagrams go
    listen_host: str = "127.0.0.1"


@dataclass
class DirectionStats:
    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    sent: int = 0


@dataclass
class _RouteState:
    route: Route
    down: socket.socket                    # bound at listen_port, talks to the vehicle
    up: socket.socket                      # ephemeral, talks to the ground station
    vehicle_addr: tuple[str, int] | None = None
    to_gcs: DirectionStats = field(default_factory=DirectionStats)
    to_vehicle: DirectionStats = field(default_factory=DirectionStats)


class FaultProxy:
    """Run with ``start()`` (background thread) or ``serve_forever()``; ``stop()`` ends it."""

    def __init__(self, routes: list[Route], uplink: Impairment = Impairment(),
                 downlink: Impairment | None = None, time_scale: float = 1.0, seed: int = 0):
        if time_scale <= 0:
            raise ValueError(f"time_scale: must be > 0 (got {time_scale!r})")
        self.to_gcs_impairment = uplink
        self.to_vehicle_impairment = downlink if downlink is not None else uplink
        self.time_scale = time_scale
        self._rng = random.Random(seed)
        self._sel = selectors.DefaultSelector()
        self._queue: list[tuple[float, int, socket.socket, tuple[str, int] | None, bytes, _RouteState]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._forced_outage_until = 0.0
        # vehicle clock reference (see the module doc): route, (elapsed, clock) at first, (wall, clock) last
        self._clock_route: _RouteState | None = None
        self._clock_first: tuple[float, float] = (0.0, 0.0)
        self._clock_last: tuple[float, float] = (0.0, 0.0)
        self.routes: list[_RouteState] = []
        for r in routes:
            down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            down.bind((r.listen_host, r.listen_port))
            down.setblocking(False)
            up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            up.bind(("127.0.0.1", 0))
            up.setblocking(False)
            state = _RouteState(r, down, up)
            self._sel.register(down, selectors.EVENT_READ, (state, True))
            self._sel.register(up, selectors.EVENT_READ, (state, False))
            self.routes.append(state)

    def outage(self, duration_s: float) -> None:
        """Drop everything in both directions for duration_s (scaled like the delays) from now."""
        self._forced_outage_until = time.monotonic() + duration_s / self.time_scale

    def elapsed_s(self, now: float | None = None) -> float:
        """Seconds since the proxy started, on the vehicles' clock (see the module doc)."""
        now = time.monotonic() if now is None else now
        if self._clock_route is None:
            return (now - self._t0) * self.time_scale
        (elapsed0, clock0), (wall1, clock1) = self._clock_first, self._clock_last
        return elapsed0 + (clock1 - clock0) + (now - wall1) * self.time_scale

    def _note_clock(self, state: _RouteState, data: bytes, now: float) -> None:
        if self._clock_route is not None and state is not self._clock_route:
            return
        clock = vehicle_clock_s(data)
        if clock is None:
            return
        if self._clock_route is None or clock < self._clock_last[1] - 1.0:   # first, or a reboot
            self._clock_first = (self.elapsed_s(now), clock)
            self._clock_route = state
        elif clock < self._clock_last[1]:
            return                                                              # reordered
        self._clock_last = (now, clock)

    def _in_outage(self, imp: Impairment, now: float) -> bool:
        if now < self._forced_outage_until:
            return True
        if not imp.outages:
            return False
        elapsed = self.elapsed_s(now)
        return any(start <= elapsed < start + dur for start, dur in imp.outages)

    def _schedule(self, data: bytes, sock: socket.socket, addr, imp: Impairment,
                  stats: DirectionStats, state: _RouteState, now: float) -> None:
        stats.received += 1
        if addr is None or self._in_outage(imp, now) or self._rng.random() < imp.loss:
            stats.dropped += 1
            return
        copies = 2 if self._rng.random() < imp.duplicate else 1
        stats.duplicated += copies - 1
        for _ in range(copies):
            delay = imp.latency_s + (self._rng.uniform(-imp.jitter_s, imp.jitter_s) if imp.jitter_s else 0.0)
            if self._rng.random() < imp.reorder:
                delay += imp.reorder_delay_s
                stats.reordered += 1
            due = now + max(0.0, delay) / self.time_scale
            heapq.heappush(self._queue, (due, next(self._seq), sock, addr, data, state))

    def _flush_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, sock, addr, data, state = heapq.heappop(self._queue)
            try:
                sock.sendto(data, addr)
            except OSError:
                continue  # the far end is not listening (yet); a real network loses it too
            (state.to_gcs if sock is state.up else state.to_vehicle).sent += 1

    def serve_forever(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = 0.05 if not self._queue else max(0.0, min(0.05, self._queue[0][0] - now))
            for key, _ in self._sel.select(timeout):
                state, from_vehicle = key.data
                sock = key.fileobj
                while True:
                    try:
                        data, addr = sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # ICMP port unreachable on loopback surfaces here; keep relaying
                    now = time.monotonic()
                    if from_vehicle:
                        state.vehicle_addr = addr
                        self._note_clock(state, data, now)
                        self._schedule(data, state.up, state.route.forward, self.to_gcs_impairment,
                                       state.to_gcs, state, now)
                    else:
                        self._schedule(data, state.down, state.vehicle_addr, self.to_vehicle_impairment,
                                       state.to_vehicle, state, now)
            self._flush_due(time.monotonic())

    def start(self) -> "FaultProxy":
        self._thread = threading.Thread(target=self.serve_forever, name="fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for state in self.routes:
            for s in (state.down, state.up):
                self._sel.unregister(s)
                s.close()
        self._sel.close()

    def stats(self) -> list[dict]:
        return [{"listen_port": s.route.listen_port, "forward": list(s.route.forward),
                 "to_gcs": vars(s.to_gcs).copy(), "to_vehicle": vars(s.to_vehicle).copy()} for s in self.routes]

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

"""MAVLink vehicle links over pymavlink: the pymavlink transport of the link core.

``MavConnection`` owns one pymavlink connection (udpin/udpout/tcp/serial URL) and one receive
thread; it demultiplexes frames by source system id to ``VehicleLink`` objects, so several
vehicles behind one port (a router, a multi-vehicle simulator) are told apart. Malformed frames
are dropped and counted, never raised. On ``udpin`` each vehicle is answered at the address it
was last heard from (pymavlink alone would send every frame to every peer).

``VehicleLink`` is one vehicle: bridge.linkcore.LinkCore (telemetry cache, events, loss, clocks,
setpoints, waits) fed from every frame it decodes, plus what only this transport does (its
capabilities, bridge.linkapi: PARAMS, MODES_BY_NAME, COMMANDS): commands with COMMAND_ACK
handling, retries and timeouts (``CommandError`` names the vehicle, the command and the result),
parameters in the dialect's encoding, modes by name, stream requests, and the setpoint stream's
keepalive (the last setpoint resent, carried along its feed-forward: LinkCore's Setpoint.carried).

Timeouts here are wall-clock bounds on waiting for a reply, never a model of vehicle time; the
vehicle's own clock (time_boot_ms) is exposed as ``Telemetry.clock_s``.
"""
from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its wire protocol
from pymavlink import mavutil  # noqa: E402

from bridge.autopilots import AutopilotStrategy  # noqa: E402
from bridge.errors import CommandError, LinkError, LinkTimeout  # noqa: E402
from bridge.linkapi import COMMANDS, MODES_BY_NAME, PARAMS  # noqa: E402
from bridge.linkcore import LinkConfig, LinkCore, Setpoint  # noqa: E402
from bridge.stats import RoundTrip  # noqa: E402
from bridge.tlog import TlogWriter  # noqa: E402
from bridge.wire import parse_datagram  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # someone imported mavutil in v1 mode first
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

# Shortest wall time a command or parameter round trip is given before it is resent.
MIN_ROUND_TRIP_S = 0.1
# TEMPORARILY_REJECTED commands are asked again after this (wall s), doubling up to the max.
BUSY_BACKOFF_S = 0.5
BUSY_BACKOFF_MAX_S = 4.0
# How long a refused command waits for the vehicle's STATUSTEXT saying why (wall s).
REASON_WAIT_S = 0.3
# A requested stream rate counts as set once this many frames came at it (set_message_interval)
STREAM_CONFIRM_FRAMES = 4
_FIELDS_OF = {msg_id: cls.fieldnames for msg_id, cls in mavlink.mavlink_map.items()}


def _durations(waits: Sequence[float]) -> str:
    lo, hi = min(waits), max(waits)
    return f"{lo:.3g} s" if hi - lo < 1e-3 else f"{lo:.3g}-{hi:.3g} s"


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"RESULT {result}"


@dataclass
class _Pending:
    result: int | None = None
    progress: bool = False


class VehicleLink(LinkCore):
    """One vehicle behind a MavConnection. Create with ``MavConnection.vehicle(sysid)``."""

    capabilities = frozenset({PARAMS, MODES_BY_NAME, COMMANDS})

    def __init__(self, conn: "MavConnection", sysid: int):
        super().__init__(conn.cfg, sysid, f"vehicle {sysid}")
        self.conn = conn
        self._cmd_lock = threading.Lock()    # one command in flight per vehicle
        self._pending: dict[int, _Pending] = {}
        self.round_trip = RoundTrip()        # how fast this vehicle answers (commands and parameters)
        self._params: dict[str, tuple[float, int]] = {}
        self._param_waits: set[str] = set()
        self._sp_last_wall = math.nan       # last time any setpoint frame went out
        # msg id -> the vehicle clock at its latest arrivals, while a SET_MESSAGE_INTERVAL for it is pending
        self._stream_watch: dict[int, deque] = {}
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ receive side
    @property
    def endpoint_url(self) -> str:
        return self.conn.url

    def _handle(self, msg) -> None:
        """Update the cache from one frame (receive thread)."""
        mtype = msg.get_type()
        with self._cv:
            self._frame(msg, time.monotonic())
            handler = _HANDLERS.get(mtype)
            if handler is not None:
                handler(self, msg)
            if self._stream_watch:
                arrivals = self._stream_watch.get(msg.get_msgId())
                if arrivals is not None:
                    arrivals.append(msg.time_boot_ms * 1e-3)
            self._cv.notify_all()
        if mtype == "LOCAL_POSITION_NED":  # what fleet waiters wait for; not every frame
            self._notify_listeners()

    def _on_local(self, m) -> None:
        self._pos_clock = m.time_boot_ms * 1e-3
        self._set_position(self._pos_clock, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))

    def _on_attitude(self, m) -> None:
        self._set_attitude(m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw)

    def _on_ext_state(self, m) -> None:
        self._set_landed(m.landed_state)

    def _on_sys_status(self, m) -> None:
        v = m.voltage_battery * 1e-3 if m.voltage_battery != 65535 else math.nan
        pct = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan
        self._batt = (v, pct)
        self._on_sys_status_health(m)

    def _on_battery(self, m) -> None:
        volts = [c for c in m.voltages if c != 65535]
        v = sum(volts) * 1e-3 if volts else self._batt[0]
        pct = float(m.battery_remaining) if m.battery_remaining >= 0 else self._batt[1]
        self._batt = (v, pct)

    def _on_gps(self, m) -> None:
        self._fix = int(m.fix_type)

    def _on_global(self, m) -> None:
        self._global = np.array([m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3])

    def _on_home(self, m) -> None:
        self._home = np.array([m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3])
        self._home_local = np.array([m.x, m.y, m.z], dtype=float)

    def _on_ack(self, m) -> None:
        if getattr(m, "target_system", 0) not in (0, self.cfg.gcs_sysid):
            return  # another GCS's command
        p = self._pending.get(m.command)
        if p is not None:
            if m.result == mavlink.MAV_RESULT_IN_PROGRESS:
                p.progress = True
            else:
                p.result = m.result

    def _on_param(self, m) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        self._params[name] = (m.param_value, m.param_type)
        self._param_waits.discard(name)

    # ------------------------------------------------------------------ sending
    @property
    def mav(self):
        """The pymavlink encoder (use its *_encode methods, then send_msg)."""
        return self.conn.mav

    def send_msg(self, msg) -> None:
        self.conn.send(msg, self.sysid)
        self.stats.sent += 1

    def command(self, command: int, params: Sequence[float] = (), *, timeout_s: float | None = None,
                retries: int | None = None, component: int = 1,
                confirmed: Callable[[], bool] | None = None) -> None:
        """COMMAND_LONG with ACK; resends with confirmation+1 on silence. CommandError on failure.

        ``confirmed`` (checked under the telemetry lock on every frame) is the command's effect
        seen in telemetry, e.g. the HEARTBEAT's mode: once it holds the command succeeded even if
        its ACK was lost. Without it a lost ACK on a lossy link costs a full command_timeout_s
        (wall; K x that in a simulator's time at speedup K) and a resend. A resend refused
        because the first copy already acted (ArduCopter answers a second NAV_TAKEOFF with FAILED
        while the first one climbs) counts as done once ``confirmed`` holds within a round trip.

        TEMPORARILY_REJECTED (PX4 refuses to arm while its preflight checks settle; a busy
        autopilot) is asked again with back-off for up to cfg.busy_retry_s; DENIED, FAILED and the
        rest end at once, with the vehicle's own reason (its latest STATUSTEXT) in the error."""
        name = command_name(command)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"{name}: at most 7 params, got {len(params)}")
        fixed_timeout_s = timeout_s
        retries = self.cfg.command_retries if retries is None else retries
        with self._cmd_lock:
            started = time.monotonic()
            busy_until = started + self.cfg.busy_retry_s
            backoff = BUSY_BACKOFF_S
            attempt = 0
            waited = []
            while attempt <= retries:
                timeout_s = self._round_trip_timeout() if fixed_timeout_s is None else fixed_timeout_s
                waited.append(timeout_s)
                result = self._command_once(command, component, attempt, p, timeout_s, confirmed)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    return
                if result is None:
                    attempt += 1
                    continue
                if attempt and confirmed is not None and self._confirmed_within(confirmed, timeout_s):
                    return
                if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and time.monotonic() + backoff < busy_until:
                    self.note("busy", f"{name} temporarily rejected{self.last_text(started)}; asking again "
                              f"in {backoff:g} s")
                    time.sleep(backoff)
                    backoff = min(2.0 * backoff, BUSY_BACKOFF_MAX_S)
                    attempt = 0
                    continue
                self.stats.command_failures += 1
                raise CommandError(self.sysid, name, result_name(result),
                                   self._reason_since(started).removeprefix("; "))
            self.stats.command_failures += 1
            raise CommandError(self.sysid, name, "TIMEOUT",
                               f"no COMMAND_ACK after {retries + 1} attempts of {_durations(waited)}")

    def _command_once(self, command: int, component: int, attempt: int, p: list[float], timeout_s: float,
                      confirmed: Callable[[], bool] | None) -> int | None:
        """Send one COMMAND_LONG; its MAV_RESULT, ACCEPTED if ``confirmed`` held first, None on silence."""
        pending = _Pending()
        with self._cv:
            self._pending[command] = pending
        if attempt:
            self.stats.command_retries += 1
        sent = time.monotonic()
        self.send_msg(self.mav.command_long_encode(self.sysid, component, command, attempt, *p))
        deadline = sent + timeout_s
        with self._cv:
            try:
                while pending.result is None and not pending.progress:
                    if confirmed is not None and confirmed():
                        return mavlink.MAV_RESULT_ACCEPTED
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.round_trip.timed_out()
                        return None
                    self._cv.wait(left)
                if attempt == 0:   # the one copy sent answered it (Karn's rule)
                    self.round_trip.sample(time.monotonic() - sent)
                else:
                    self.round_trip.answered_resend(time.monotonic() - sent)
                deadline = time.monotonic() + timeout_s
                while pending.result is None:
                    if confirmed is not None and confirmed():
                        return mavlink.MAV_RESULT_ACCEPTED
                    left = deadline - time.monotonic()
                    if left <= 0:
                        if not pending.progress:
                            return None
                        deadline = time.monotonic() + timeout_s  # IN_PROGRESS: keep waiting
                        pending.progress = False
                        continue
                    self._cv.wait(left)
                return pending.result
            finally:
                self._pending.pop(command, None)

    def _confirmed_within(self, confirmed: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not confirmed():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def _reason_since(self, started: float) -> str:
        """The vehicle's explanation of a refusal: autopilots send it as a STATUSTEXT around the
        ACK, sometimes just after it, so wait a moment for one that is not there yet."""
        deadline = time.monotonic() + REASON_WAIT_S
        with self._cv:
            while self.statustext.latest(started) is None and time.monotonic() < deadline:
                self._cv.wait(max(0.0, deadline - time.monotonic()))
        return self.last_text(started)

    def _round_trip_timeout(self) -> float:
        """command_timeout_s of the vehicle's time, in wall seconds: a simulator at speedup K
        answers K x sooner, and a lost frame must not cost it K x the retry time (on a lossy
        link, 4 s of vehicle time per retry at speedup 4 kept vehicles armed on the ground past
        PX4's COM_DISARM_PRFLT while the others were still being engaged). Longer when the
        vehicle is measured to answer slower than that, or has just left attempts unanswered
        (RoundTrip): a resend it had no time to answer only queues more work in front of it."""
        return self.round_trip.timeout(max(MIN_ROUND_TRIP_S, self.cfg.command_timeout_s / self._rate.rate))

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """Ask for msg_id at rate_hz (<= 0: stop it). A stream stamped with the vehicle's clock
        (time_boot_ms) confirms its own rate: once it arrives at it the request holds even if its
        ACK was lost - on a 20 % lossy link, ACKs that never came cost 6-16 s of resends per
        vehicle. Unstamped messages need the ACK (arrivals bunch up on a loaded host)."""
        if rate_hz <= 0 or "time_boot_ms" not in _FIELDS_OF.get(msg_id, ()):
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, -1.0 if rate_hz <= 0 else 1e6 / rate_hz])
            return
        interval_s = 1.0 / rate_hz
        with self._cv:   # arrivals from the request on
            arrivals = self._stream_watch[msg_id] = deque(maxlen=STREAM_CONFIRM_FRAMES)

        def at_rate() -> bool:
            if len(arrivals) < STREAM_CONFIRM_FRAMES:
                return False
            mean = (arrivals[-1] - arrivals[0]) / (len(arrivals) - 1)
            return 0.75 * interval_s <= mean <= 1.33 * interval_s
        try:
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 * interval_s], confirmed=at_rate)
        finally:
            with self._cv:
                self._stream_watch.pop(msg_id, None)

    def request_streams(self, rate_hz: float | None = None) -> list[str]:
        """Ask for telemetry at rate_hz via the strategy; returns the refusals (not fatal)."""
        return self._require_strategy().request_streams(self, rate_hz or self.cfg.stream_rate_hz)

    # ------------------------------------------------------------------ params
    def get_param(self, name: str, timeout_s: float | None = None) -> float:
        """Read a parameter (decoded with the dialect's encoding)."""
        strategy = self._require_strategy()
        pid = self._param_id(name)
        waited = []
        for attempt in range(self.cfg.param_retries + 1):
            wait_s = self._round_trip_timeout() if timeout_s is None else timeout_s
            waited.append(wait_s)
            with self._cv:
                self._params.pop(name, None)
                self._param_waits.add(name)
            self.send_msg(self.mav.param_request_read_encode(self.sysid, 1, pid, -1))
            got = self._wait_param(name, wait_s, attempt)
            if got is not None:
                return strategy.decode_param(*got)
        raise CommandError(self.sysid, f"PARAM_REQUEST_READ {name}", "TIMEOUT",
                           f"no PARAM_VALUE after {len(waited)} attempts of {_durations(waited)}")

    def set_param(self, name: str, value: float, param_type: int | None = None,
                  timeout_s: float | None = None) -> float:
        """Write a parameter and confirm it from the echoed PARAM_VALUE; returns the new value."""
        strategy = self._require_strategy()
        if not math.isfinite(float(value)):
            raise ValueError(f"{self.name}: parameter {name} value must be finite, got {value!r}")
        if param_type is None:
            with self._cv:
                known = self._params.get(name)
            if known is None:
                self.get_param(name, timeout_s)
                with self._cv:
                    known = self._params[name]
            param_type = known[1]
        pid = self._param_id(name)
        raw = strategy.encode_param(value, param_type)
        kept = None
        for attempt in range(self.cfg.param_retries + 1):
            wait_s = self._round_trip_timeout() if timeout_s is None else timeout_s
            with self._cv:
                self._params.pop(name, None)
                self._param_waits.add(name)
            self.send_msg(self.mav.param_set_encode(self.sysid, 1, pid, raw, param_type))
            got = self._wait_param(name, wait_s, attempt)
            if got is None:
                continue
            now = strategy.decode_param(*got)
            if math.isclose(now, float(value), rel_tol=1e-6, abs_tol=1e-6):
                return now
            # The old value may be a late answer to an earlier read or write of ours (a slow
            # autopilot, a resend): only a vehicle that keeps answering it refused the value.
            kept = now
        if kept is not None:
            raise CommandError(self.sysid, f"PARAM_SET {name}={value}", "REJECTED",
                               f"the vehicle kept {kept}{self.last_text()}")
        raise CommandError(self.sysid, f"PARAM_SET {name}={value}", "TIMEOUT", "no PARAM_VALUE echo")

    def _param_id(self, name: str) -> bytes:
        pid = name.encode("ascii", errors="strict") if name.isascii() else b""
        if not pid or len(pid) > 16:
            raise ValueError(f"{self.name}: parameter name {name!r} must be 1-16 ASCII characters")
        return pid

    def _wait_param(self, name: str, timeout_s: float, attempt: int = 1) -> tuple[float, int] | None:
        """The PARAM_VALUE for name within timeout_s (None: silence); attempt 0 (the request sent
        once) measures the round trip."""
        sent = time.monotonic()
        deadline = sent + timeout_s
        with self._cv:
            while name in self._param_waits:
                left = deadline - time.monotonic()
                if left <= 0:
                    self._param_waits.discard(name)
                    self.round_trip.timed_out()
                    return None
                self._cv.wait(left)
            if attempt == 0:
                self.round_trip.sample(time.monotonic() - sent)
            else:
                self.round_trip.answered_resend(time.monotonic() - sent)
            return self._params.get(name)

    # ------------------------------------------------------------------ actions
    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        """DO_SET_MODE by name, confirmed by the HEARTBEAT."""
        params = self._require_strategy().mode_params(mode)
        self.commanded_mode = mode
        # confirmed by the HEARTBEAT, so resent as often as a parameter (a lost ACK is harmless)
        self.command(mavlink.MAV_CMD_DO_SET_MODE, params, retries=self.cfg.param_retries,
                     confirmed=lambda: self._mode == mode)
        self.wait_until(lambda t: t.mode == mode, timeout_s, f"mode {mode}")

    def enter_offboard(self, timeout_s: float = 10.0) -> None:
        """The strategy's offboard_mode by DO_SET_MODE."""
        self.set_mode(self._require_strategy().offboard_mode, timeout_s)

    def arm(self, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], retries=self.cfg.param_retries,
                     confirmed=lambda: self._armed)
        self.wait_until(lambda t: t.armed, timeout_s, "armed")

    def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196 if force else 0])
        self.wait_until(lambda t: not t.armed, timeout_s, "disarmed")

    def _takeoff(self, strategy: AutopilotStrategy, alt_m: float) -> None:
        strategy.takeoff(self, alt_m)   # the dialect's NAV_TAKEOFF

    def land(self) -> None:
        """NAV_LAND here. The setpoint stream (if any) runs until the vehicle is in its land mode:
        stopped first, a LAND command lost on the way (a 1 s wall retry, K x that at speedup K)
        would leave PX4 without setpoints for COM_OF_LOSS_T and trip its offboard-loss failsafe."""
        strategy = self._require_strategy()
        self.commanded_mode = strategy.land_mode
        try:
            # resent as often as a parameter: at 20 % loss each way 4 attempts still fail 1 in 60
            self.command(mavlink.MAV_CMD_NAV_LAND, strategy.land_params, retries=self.cfg.param_retries,
                         confirmed=lambda: self._mode == strategy.land_mode)
        finally:
            self.stop_streaming()

    def hold(self, timeout_s: float = 5.0) -> None:
        """The hold mode; the setpoint stream stops once the vehicle is in it (see land)."""
        try:
            self.set_mode(self._require_strategy().hold_mode, timeout_s)
        finally:
            self.stop_streaming()

    def stop_offboard(self, timeout_s: float = 5.0) -> None:
        self.hold(timeout_s)

    # ------------------------------------------------------------------ setpoint stream
    def _transmit_setpoint(self, sp: Setpoint, yaw_given: bool) -> None:
        self._send_sp(sp)

    def _send_sp(self, sp: Setpoint) -> None:
        ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        self.send_msg(self.mav.set_position_target_local_ned_encode(
            ms, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, sp.mask,
            *sp.pos, *sp.vel, *sp.acc, sp.yaw, 0.0))
        self._sp_last_wall = time.monotonic()

    def _keepalive(self, now: float) -> None:
        sp = self._sp
        if sp is None:
            return
        # a vehicle running K x faster than wall time needs K x the wall rate to see the same
        period = min(1.0 / self.cfg.keepalive_hz, 1.0 / (self.cfg.keepalive_vehicle_hz * self._rate.rate))
        if now - self._sp_last_wall >= period:
            self.stats.keepalives += 1
            self._send_sp(sp.carried((now - self._sp_user_wall) * self._rate.rate))


_HANDLERS: dict[str, Callable[[VehicleLink, object], None]] = {
    "HEARTBEAT": VehicleLink._on_heartbeat,
    "LOCAL_POSITION_NED": VehicleLink._on_local,
    "ATTITUDE": VehicleLink._on_attitude,
    "EXTENDED_SYS_STATE": VehicleLink._on_ext_state,
    "SYS_STATUS": VehicleLink._on_sys_status,
    "BATTERY_STATUS": VehicleLink._on_battery,
    "GPS_RAW_INT": VehicleLink._on_gps,
    "GLOBAL_POSITION_INT": VehicleLink._on_global,
    "HOME_POSITION": VehicleLink._on_home,
    "COMMAND_ACK": VehicleLink._on_ack,
    "PARAM_VALUE": VehicleLink._on_param,
    "STATUSTEXT": VehicleLink._on_statustext,
}


class MavConnection:
    """One pymavlink connection, one receive thread, demultiplexed by source system id."""

    def __init__(self, url: str, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None):
        self.url = url
        self.cfg = cfg
        self.tlog = tlog
        try:
            self._conn = mavutil.mavlink_connection(url, source_system=cfg.gcs_sysid,
                                                    source_component=cfg.gcs_compid,
                                                    autoreconnect=True)
        except Exception as e:  # pymavlink raises bare exceptions of many kinds for bad URLs
            raise LinkError(f"cannot open MAVLink connection {url!r}: {e}") from e
        self.mav = self._conn.mav
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            self._conn.setup_signing(cfg.signing_key, sign_outgoing=True)
        self._udp = isinstance(self._conn, mavutil.mavudp)
        self._udp_server = self._udp and self._conn.udp_server
        if self._udp and cfg.udp_rcvbuf_bytes:
            try:   # not fatal: the kernel's default buffer works, it only overflows sooner
                self._conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, cfg.udp_rcvbuf_bytes)
            except OSError:
                pass
        self._send_lock = threading.Lock()
        self._links: dict[int, VehicleLink] = {}
        self._addr: dict[int, tuple] = {}          # sysid -> UDP address last heard from
        self._addr_sysid: dict[tuple, int] = {}
        self.heard: dict[int, int] = {}            # sysid -> HEARTBEAT.autopilot, for discovery
        self._last_heartbeat: dict[int, object] = {}
        self.bad_frames = 0                        # malformed frames not attributable to a vehicle
        self.foreign_frames = 0                    # frames from sysids without a link
        self._heard_cv = threading.Condition()
        self._running = True
        self._thread = threading.Thread(target=self._run, name=f"mav-rx {url}", daemon=True)
        self._thread.start()

    # ---- vehicles
    def vehicle(self, sysid: int) -> VehicleLink:
        """The link for system id sysid on this connection (created on first use)."""
        if not 1 <= sysid <= 254:
            raise ValueError(f"system id must be 1..254, got {sysid}")
        link = self._links.get(sysid)
        if link is None:
            link = VehicleLink(self, sysid)
            hb = self._last_heartbeat.get(sysid)
            if hb is not None:
                link._handle(hb)  # discovered already: start from its last HEARTBEAT, not the next
            self._links[sysid] = link
        return link

    def discover(self, count: int, timeout_s: float) -> list[int]:
        """Wait until `count` autopilot system ids were heard; returns them sorted."""
        deadline = time.monotonic() + timeout_s
        with self._heard_cv:
            while len(self.heard) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"{self.url}: heard {len(self.heard)} of {count} vehicles "
                                      f"(system ids {sorted(self.heard)}) within {timeout_s:g} s")
                self._heard_cv.wait(min(left, 0.1))
            return sorted(self.heard)[:count] if len(self.heard) > count else sorted(self.heard)

    # ---- sending
    def send(self, msg, sysid: int = 0) -> None:
        """Pack (and sign) msg and send it to vehicle sysid (0 = every peer)."""
        with self._send_lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            self.mav.total_packets_sent += 1
            if self._udp_server:
                addrs = [self._addr[sysid]] if sysid in self._addr else list(set(self._addr.values()))
                for a in addrs:
                    try:
                        self._conn.port.sendto(buf, a)
                    except OSError:
                        pass  # a peer gone away; the heartbeat timeout will tell
            else:
                try:
                    self._conn.write(buf)
                except OSError:
                    pass
        if self.tlog is not None:
            self.tlog.write(buf)

    # ---- receiving
    def _run(self) -> None:
        next_hb = 0.0
        next_check = 0.0
        tick = min(0.05, 0.5 / self.cfg.keepalive_hz)  # select timeout: fine enough for keepalives
        while self._running:
            try:
                drained = self._poll(tick)
            except Exception:  # a broken datagram must never kill the receive thread
                self.bad_frames += 1
                drained = False
            now = time.monotonic()
            for link in list(self._links.values()):
                link._keepalive(now)
            # Judge heartbeat loss only with nothing left queued: after this thread was starved
            # of CPU the socket buffer still holds the heartbeats it has not read yet.
            if drained and now >= next_check:
                next_check = now + 0.1
                for link in list(self._links.values()):
                    link._check_lost(now)
            if now >= next_hb:
                next_hb = now + 1.0 / self.cfg.gcs_heartbeat_hz
                self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                    0, 0, mavlink.MAV_STATE_ACTIVE))

    def _poll(self, timeout: float) -> bool:
        """Receive what is queued (waiting up to timeout); True if nothing is left queued."""
        if self._udp:
            sock = self._conn.port
            r, _, _ = select.select([sock], [], [], timeout)
            if not r:
                return True
            for _ in range(256):  # at most this many, then let keepalives run
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    return True
                except OSError:
                    return True  # e.g. ECONNREFUSED on udpout before the peer is up
                self._feed(data, addr)
            return False
        msg = self._conn.recv_msg()
        if msg is None:
            self._conn.select(timeout)
            return True
        self._dispatch(msg, None)
        for _ in range(256):
            msg = self._conn.recv_msg()
            if msg is None:
                return True
            self._dispatch(msg, None)
        return False

    def _feed(self, data: bytes, addr) -> None:
        msgs = parse_datagram(self.mav, data)
        if msgs is None:
            self._bad(addr)
            return
        for m in msgs:
            self._dispatch(m, addr)

    def _bad(self, addr) -> None:
        sysid = self._addr_sysid.get(addr) if addr is not None else None
        if sysid is None and len(self._links) == 1:
            sysid = next(iter(self._links))
        if sysid is not None and sysid in self._links:
            self._links[sysid].stats.bad += 1
        else:
            self.bad_frames += 1

    def _dispatch(self, msg, addr) -> None:
        if msg.get_type() == "BAD_DATA":
            self._bad(addr)
            return
        sysid = msg.get_srcSystem()
        if sysid == self.cfg.gcs_sysid or sysid == 0:
            return  # our own echo or another GCS sharing our id
        if addr is not None and self._addr.get(sysid) != addr:
            self._addr[sysid] = addr
            self._addr_sysid[addr] = sysid
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        if msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self._last_heartbeat[sysid] = msg
            if sysid not in self.heard:
                with self._heard_cv:
                    self.heard[sysid] = msg.autopilot
                    self._heard_cv.notify_all()
        link = self._links.get(sysid)
        if link is None:
            self.foreign_frames += 1
            return
        link._handle(msg)

    def close(self) -> None:
        self._running = False
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        try:
            self._conn.close()
        except OSError:
            pass

    def __enter__(self) -> "MavConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(url: str, sysid: int, cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None,
            timeout_s: float = 10.0) -> VehicleLink:
    """Open url, wait for vehicle sysid's HEARTBEAT, return its link (the connection is link.conn)."""
    conn = MavConnection(url, cfg, tlog)
    link = conn.vehicle(sysid)
    try:
        link.wait_heartbeat(timeout_s)
    except Exception:
        conn.close()
        raise
    return link

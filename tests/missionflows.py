"""Mission-protocol client flows with pymavlink, as a ground station runs them (QGroundControl's
download on connect, a survey upload, MAVProxy's `wp` commands), with their assertions.

The same flows run against sim-vehicle (tests/integration/test_mission_protocol.py) and against the
real PX4 / ArduCopter SITL (tests/sitl/test_mission_sitl.py), so both are held to the same
assertions; `kind` ("px4" or "ardupilot") selects the autopilot's documented differences. Times
are vehicle times (time_boot_ms of its telemetry); wall timeouts are only a safety net.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pymavlink import mavutil
from simproc import MavClient

M = mavutil.mavlink
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
PX4_MISSION = (4, 4)          # AUTO.MISSION main/sub mode
AP_AUTO, AP_GUIDED = 3, 4
EARTH_M_PER_DEG = 111_320.0
ARM_READY_WALL_S = 120.0      # a real SITL refuses arming while its estimator settles (~30-40 s)


@dataclass(frozen=True)
class Wp:
    """A mission item as the test writes it: command, params, metres north/east of the start, altitude."""
    command: int
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    north: float = 0.0
    east: float = 0.0
    alt: float = 5.0


def connect(url: str, kind: str) -> MavClient:
    """A ground station on `url` that has heard the vehicle's heartbeat and position."""
    gcs = MavClient(url)
    gcs.wait(lambda: (hb := gcs.latest.get("HEARTBEAT")) and hb.get_srcComponent() == 1, "heartbeat")
    gcs.target_system = gcs.latest["HEARTBEAT"].get_srcSystem()
    if kind == "ardupilot":   # ArduCopter streams nothing else until asked
        gcs.mav.request_data_stream_send(gcs.target_system, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
    gcs.wait(lambda: gcs.latest.get("GLOBAL_POSITION_INT") and gcs.latest.get("MISSION_CURRENT"),
             "position and MISSION_CURRENT", wall_timeout=90.0)
    return gcs


class Items:
    """Mission items at metres north/east of an origin (the vehicle's start)."""

    def __init__(self, gcs: MavClient):
        g = gcs.latest["GLOBAL_POSITION_INT"]
        self.lat0, self.lon0 = g.lat * 1e-7, g.lon * 1e-7

    def latlon(self, north: float, east: float) -> tuple[int, int]:
        lat = self.lat0 + north / EARTH_M_PER_DEG
        lon = self.lon0 + east / (EARTH_M_PER_DEG * math.cos(math.radians(self.lat0)))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def message(self, gcs: MavClient, seq: int, wp: Wp, frame: int = REL_INT):
        return M.MAVLink_mission_item_int_message(gcs.target_system, 1, seq, frame, wp.command, 0, 1, *wp.params,
                                                  *self.latlon(wp.north, wp.east), wp.alt, 0)

    def offset(self, lat_e7: int, lon_e7: int) -> tuple[float, float]:
        """Metres north/east of the origin."""
        return ((lat_e7 * 1e-7 - self.lat0) * EARTH_M_PER_DEG,
                (lon_e7 * 1e-7 - self.lon0) * EARTH_M_PER_DEG * math.cos(math.radians(self.lat0)))


def mission_of(kind: str, wps: list[Wp]) -> list[Wp]:
    """ArduPilot's mission starts with item 0, home: an uploaded one is a placeholder."""
    return ([Wp(M.MAV_CMD_NAV_WAYPOINT, north=100.0, alt=33.0)] if kind == "ardupilot" else []) + wps


def _next(gcs: MavClient, types: tuple[str, ...], wall_s: float = 15.0):
    """The next message of one of `types`; everything before it is taken in (the vehicle clock)."""
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = gcs.conn.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        gcs._take(m)
        if m.get_type() in types:
            return m
    return None


def upload(gcs: MavClient, messages, answer=None) -> tuple[int, list[tuple[float, str, int]]]:
    """MISSION_COUNT then each requested item; `answer(request, log)` may return False to leave a
    request unanswered or a list of messages to send instead. Returns (MISSION_ACK type, log of
    (vehicle time, request type, seq))."""
    gcs.drain()
    log: list[tuple[float, str, int]] = []
    gcs.mav.mission_count_send(gcs.target_system, 1, len(messages), 0)
    while True:
        m = _next(gcs, ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"))
        assert m is not None, f"upload: no request or ACK; log {log}; texts {gcs.texts[-3:]}"
        if m.get_type() == "MISSION_ACK":
            return m.type, log
        log.append((gcs.t, m.get_type(), m.seq))
        reply = answer(m, log) if answer else None
        if reply is False:
            continue
        for msg in reply or [messages[m.seq]]:
            gcs.mav.send(msg)


def download(gcs: MavClient, legacy: bool = False) -> list:
    gcs.drain()
    gcs.mav.mission_request_list_send(gcs.target_system, 1, 0)
    count = _next(gcs, ("MISSION_COUNT",))
    assert count is not None, "no MISSION_COUNT"
    items = []
    for seq in range(count.count):
        for _ in range(3):     # a GCS retries a request that got no answer
            (gcs.mav.mission_request_send if legacy else gcs.mav.mission_request_int_send)(gcs.target_system, 1, seq, 0)
            m = _next(gcs, ("MISSION_ITEM" if legacy else "MISSION_ITEM_INT",), wall_s=3.0)
            if m is not None and m.seq == seq:
                items.append(m)
                break
        else:
            raise AssertionError(f"item {seq} not sent")
    gcs.mav.mission_ack_send(gcs.target_system, 1, M.MAV_MISSION_ACCEPTED, 0)
    return items


def _expected_params(kind: str, wp: Wp) -> tuple[float, ...]:
    """What each autopilot stores of the test mission's params (measured on the real ones):
    ArduCopter keeps no acceptance radius and answers a NAV_LAND's param4 as 1."""
    if kind == "ardupilot" and wp.command == M.MAV_CMD_NAV_WAYPOINT:
        return (float(int(wp.params[0])), 0.0, 0.0, 0.0)
    if kind == "ardupilot" and wp.command == M.MAV_CMD_NAV_LAND:
        return (0.0, 0.0, 0.0, 1.0)
    return wp.params


# the round-trip mission: values both autopilots keep (hold 1 s, loiter 2 s, radius 1.5 m on PX4)
ROUND_TRIP = [Wp(M.MAV_CMD_NAV_TAKEOFF, alt=5.0), Wp(M.MAV_CMD_NAV_WAYPOINT, (1.0, 1.5, 0.0, 0.0), 10.0, 0.0, 5.0),
              Wp(M.MAV_CMD_NAV_LOITER_TIME, (2.0, 0.0, 1.0, 0.0), 10.0, 8.0, 6.0),
              Wp(M.MAV_CMD_NAV_WAYPOINT, north=3.0, east=8.0, alt=7.5), Wp(M.MAV_CMD_NAV_LAND, north=3.0, east=8.0, alt=0.0)]


def round_trip(gcs: MavClient, kind: str) -> None:
    """Upload a survey-like mission, download it (MISSION_REQUEST_INT and legacy MISSION_REQUEST):
    the same items come back, with ArduPilot's home as item 0."""
    here = Items(gcs)
    wps = mission_of(kind, ROUND_TRIP)
    result, log = upload(gcs, [here.message(gcs, s, wp) for s, wp in enumerate(wps)])
    assert result == M.MAV_MISSION_ACCEPTED, (result, gcs.texts[-3:])
    # requested in order (a slow answer may be asked for twice); ArduPilot with the legacy MISSION_REQUEST
    assert list(dict.fromkeys(seq for _, _, seq in log)) == list(range(len(wps)))
    # PX4 asks in the flavour it last heard (MISSION_REQUEST after a boot), then as the items come
    assert {kind_ for _, kind_, _ in log[1:]} == {"MISSION_REQUEST" if kind == "ardupilot" else "MISSION_REQUEST_INT"}
    gcs.wait(lambda: (mc := gcs.latest.get("MISSION_CURRENT")) and mc.total == len(wps) - (kind == "ardupilot"),
             "MISSION_CURRENT.total of the new mission")
    for legacy in (False, True):
        got = download(gcs, legacy=legacy)
        assert len(got) == len(wps)
        first = 0
        if kind == "ardupilot":
            home = got[0]
            assert (home.command, home.frame) == (M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL)
            g = gcs.latest["GLOBAL_POSITION_INT"]
            lat, lon = (home.x, home.y) if not legacy else (round(home.x * 1e7), round(home.y * 1e7))
            # home, not the uploaded placeholder 100 m north (a vehicle may stand a few metres off home)
            assert math.hypot(*here.offset(lat, lon)) < 20.0, "item 0 is not home"
            assert abs(home.z - (g.alt - g.relative_alt) / 1000.0) < 2.0, "home altitude AMSL"
            first = 1
        for seq in range(first, len(wps)):
            wp, m = wps[seq], got[seq]
            frame = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT if legacy or kind == "ardupilot"
                     else M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            assert (m.seq, m.command, m.frame, m.autocontinue) == (seq, wp.command, frame, 1), m
            assert [round(p, 4) for p in (m.param1, m.param2, m.param3, m.param4)] == \
                [round(p, 4) for p in _expected_params(kind, wp)], m
            lat, lon = (m.x, m.y) if not legacy else (round(m.x * 1e7), round(m.y * 1e7))
            north, east = here.offset(lat, lon)
            tol = 0.01 if not legacy else 1.5     # MISSION_ITEM's float32 degrees: ~1 m steps at lon 149
            assert abs(north - wp.north) < tol and abs(east - wp.east) < tol, (seq, north, east)
            assert abs(m.z - wp.alt) < 1e-3


def clear(gcs: MavClient, kind: str) -> None:
    """MISSION_CLEAR_ALL: ACCEPTED, nothing left to download, MISSION_CURRENT says so."""
    gcs.drain()
    gcs.mav.mission_clear_all_send(gcs.target_system, 1, 0)
    ack = _next(gcs, ("MISSION_ACK",))
    assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED, ack
    assert download(gcs) == []
    empty_total = 0 if kind == "ardupilot" else 65535
    gcs.wait(lambda: (mc := gcs.latest.get("MISSION_CURRENT")) and mc.total == empty_total, "empty MISSION_CURRENT")
    if kind == "ardupilot":
        assert gcs.latest["MISSION_CURRENT"].mission_state == M.MISSION_STATE_NO_MISSION


def partial_and_duplicate(gcs: MavClient, kind: str) -> None:
    """A ground station that goes quiet is re-requested the same item; an item out of sequence
    and a repeated one are ignored (PX4) or answered INVALID_SEQUENCE (ArduPilot) and the upload
    goes on; an upload left unanswered is given up (ArduPilot ACKs OPERATION_CANCELLED)."""
    here = Items(gcs)
    wps = mission_of(kind, ROUND_TRIP[:4])
    msgs = [here.message(gcs, s, wp) for s, wp in enumerate(wps)]
    quiet_seq = len(wps) - 3
    acks: list[int] = []

    def misbehave(req, log):
        asked = [seq for _, _, seq in log]
        if req.seq == quiet_seq and asked.count(quiet_seq) < 3:
            return False                                        # quiet twice: asked again
        if req.seq == quiet_seq + 1 and asked.count(req.seq) == 1:
            return [msgs[req.seq + 1], msgs[req.seq - 1]]       # out of sequence, then a repeat
        return None

    def watch_acks(req, log):
        reply = misbehave(req, log)
        if reply:
            for msg in reply:
                gcs.mav.send(msg)
                if kind == "ardupilot":
                    ack = _next(gcs, ("MISSION_ACK",), wall_s=5.0)
                    acks.append(ack.type if ack else None)
            # PX4 says nothing: it re-requests on its timer
            return False
        return reply

    result, log = upload(gcs, msgs, watch_acks)
    assert result == M.MAV_MISSION_ACCEPTED, (result, log, gcs.texts[-3:])
    times = [t for t, _, seq in log if seq == quiet_seq]
    assert len(times) == 3
    gaps = [b - a for a, b in zip(times, times[1:])]
    lo, hi = (0.6, 2.5) if kind == "ardupilot" else (0.1, 1.0)    # re-request period: 1 s / ~0.27 s
    assert all(lo <= g <= hi for g in gaps), gaps
    if kind == "ardupilot":
        assert acks == [M.MAV_MISSION_INVALID_SEQUENCE] * 2
    else:
        # the out-of-sequence item was dropped: the same item was asked for again
        assert [seq for _, _, seq in log].count(quiet_seq + 1) == 2
    got = download(gcs)
    assert [m.command for m in got] == [wp.command for wp in wps]
    assert [round(m.z, 3) for m in got[1:]] == [wp.alt for wp in wps[1:]]

    # abandoned upload: re-requested, then given up; the stored mission is what the autopilot
    # keeps of it (PX4: the old one; ArduPilot writes in place, truncated to the new count)
    gcs.drain()
    gcs.mav.mission_count_send(gcs.target_system, 1, len(wps), 0)
    t0 = gcs.t
    requests, ack = [], None
    deadline = t0 + 12.0
    while gcs.t < deadline:
        m = _next(gcs, ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "GLOBAL_POSITION_INT"), wall_s=30.0)
        assert m is not None, "telemetry stopped"
        if m.get_type() == "MISSION_ACK":
            ack = m
            break
        if m.get_type() != "GLOBAL_POSITION_INT":
            requests.append(gcs.t - t0)
    assert requests and all(seq_t < 9.0 for seq_t in requests)
    if kind == "ardupilot":
        assert ack is not None and ack.type == M.MAV_MISSION_OPERATION_CANCELLED
        assert 7.0 <= gcs.t - t0 <= 9.5, gcs.t - t0
    else:
        assert ack is None, ack
        assert 4.0 <= requests[-1] <= 6.5, requests[-4:]     # PX4 stops after its 5 s protocol timeout
    assert len(download(gcs)) == len(wps)


FLIGHT = [Wp(M.MAV_CMD_NAV_TAKEOFF, alt=5.0), Wp(M.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 0.0, 0.0), 10.0, 0.0, 5.0),
          Wp(M.MAV_CMD_NAV_WAYPOINT, north=10.0, east=8.0, alt=6.0), Wp(M.MAV_CMD_NAV_LAND, north=10.0, east=8.0, alt=0.0)]
ACCEPT_M = 2.0            # NAV_ACC_RAD / WPNAV_RADIUS defaults
ALT_ACCEPT_M = 1.0        # NAV_MC_ALT_RAD 0.8 m; ArduCopter's target is within its radius
REACHED_SLACK_M = 0.6     # GLOBAL_POSITION_INT read up to one period after the event


def arm_when_ready(gcs: MavClient) -> None:
    end = time.monotonic() + ARM_READY_WALL_S
    while True:
        result = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == M.MAV_RESULT_ACCEPTED:
            return
        assert time.monotonic() < end, f"arming refused ({result}): {gcs.texts[-3:]}"
        gcs.pump(1.0)


def fly(gcs: MavClient, kind: str, flight_s: float = 90.0) -> dict:
    """Takeoff -> 2 waypoints -> land: each item reached in order within its acceptance radius,
    landed and disarmed at the land point, inside `flight_s` of vehicle time. Returns numbers."""
    here = Items(gcs)
    wps = mission_of(kind, FLIGHT)
    result, _ = upload(gcs, [here.message(gcs, s, wp) for s, wp in enumerate(wps)])
    assert result == M.MAV_MISSION_ACCEPTED, result
    gcs.pump(0.5)
    if kind == "px4":
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *PX4_MISSION, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: gcs.latest["HEARTBEAT"].custom_mode >> 16 == 0x0404, "AUTO.MISSION in the heartbeat")
        arm_when_ready(gcs)             # PX4 takes off on arming in AUTO.MISSION
    else:
        # ArduCopter AUTO is not armable; MAVProxy arms in GUIDED and sends MISSION_START
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AP_AUTO)
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED, "armed in AUTO"
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AP_GUIDED, expect=M.MAV_RESULT_ACCEPTED)
        arm_when_ready(gcs)
        gcs.command(M.MAV_CMD_MISSION_START, 0, 0, expect=M.MAV_RESULT_ACCEPTED)
    t0 = gcs.t
    reached: list[tuple[int, float, float, float]] = []     # seq, vehicle time, horizontal miss, alt miss
    landed_at = None
    while gcs.t - t0 < flight_s:
        m = _next(gcs, ("MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT", "HEARTBEAT"), wall_s=30.0)
        assert m is not None, "telemetry stopped"
        if m.get_type() == "MISSION_ITEM_REACHED" and (not reached or reached[-1][0] != m.seq):
            wp, g = wps[m.seq], gcs.latest["GLOBAL_POSITION_INT"]
            north, east = here.offset(g.lat, g.lon)
            off = math.hypot(north - wp.north, east - wp.east) if wp.command != M.MAV_CMD_NAV_TAKEOFF else 0.0
            reached.append((m.seq, gcs.t - t0, off, abs(g.relative_alt / 1000.0 - wp.alt)))
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and not gcs.armed() and gcs.t - t0 > 3.0:
            landed_at = gcs.t - t0
            break
    assert landed_at is not None, f"not landed and disarmed within {flight_s} s; reached {reached}; {gcs.texts[-8:]}"
    first = 1 if kind == "ardupilot" else 0
    # PX4 reports the land item at touchdown; ArduCopter does not report it
    expect = list(range(first, len(wps) if kind == "px4" else len(wps) - 1))
    assert [r[0] for r in reached] == expect, (reached, gcs.texts[-8:])
    for seq, _, off, dalt in reached:
        cmd = wps[seq].command
        if cmd != M.MAV_CMD_NAV_LAND:
            assert off <= ACCEPT_M + REACHED_SLACK_M and dalt <= ALT_ACCEPT_M + REACHED_SLACK_M, (seq, off, dalt)
    g = gcs.latest["GLOBAL_POSITION_INT"]
    north, east = here.offset(g.lat, g.lon)
    land = wps[-1]
    assert math.hypot(north - land.north, east - land.east) < ACCEPT_M, (north, east)
    assert abs(g.relative_alt) < 1000, g.relative_alt     # on the ground (mm)
    if "EXTENDED_SYS_STATE" in gcs.latest:     # ArduCopter 4.7 SITL did not send it after landing
        gcs.wait(lambda: gcs.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND, "ON_GROUND")
    mode = gcs.latest["HEARTBEAT"].custom_mode
    assert (mode >> 16 == 0x0404) if kind == "px4" else mode == AP_AUTO, mode   # still in its mission mode
    return {"reached": reached, "disarmed_s": landed_at}

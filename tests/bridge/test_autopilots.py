"""Autopilot strategies, frame-alignment math, and the link's command/param/demux logic against a
scripted MAVLink responder on loopback (no simulator needed)."""
import math
import os
import socket
import struct
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from bridge.autopilots import ArduCopterStrategy, PX4Strategy, UnsupportedAutopilot, strategy_for  # noqa: E402
from bridge.fleet import origin_from_global  # noqa: E402
from bridge.errors import CommandError  # noqa: E402
from bridge.link import MavConnection  # noqa: E402
from bridge.linkcore import LinkConfig  # noqa: E402
from contracts.constants import px4_custom_mode  # noqa: E402
from contracts.frames import enu_to_ned, ned_offset_to_geodetic  # noqa: E402

M = mavlink2


# ---------------------------------------------------------------- strategies
def test_strategy_chosen_from_heartbeat_and_unknown_is_a_clear_error():
    assert isinstance(strategy_for(M.MAV_AUTOPILOT_PX4, 1), PX4Strategy)
    assert isinstance(strategy_for(M.MAV_AUTOPILOT_ARDUPILOTMEGA, 1), ArduCopterStrategy)
    with pytest.raises(UnsupportedAutopilot, match=r"vehicle 3: autopilot MAV_AUTOPILOT_GENERIC is not supported "
                                                   r"\(PX4 and ArduPilot Copter are\)"):
        strategy_for(M.MAV_AUTOPILOT_GENERIC, 3)
    with pytest.raises(UnsupportedAutopilot, match="autopilot id 250"):
        strategy_for(250, 7)


@pytest.mark.parametrize("mode,main,sub", [("OFFBOARD", 6, 0), ("POSCTL", 3, 0), ("AUTO.TAKEOFF", 4, 2),
                                           ("AUTO.LOITER", 4, 3), ("AUTO.LAND", 4, 6), ("AUTO.RTL", 4, 5)])
def test_px4_custom_mode_round_trip(mode, main, sub):
    s = PX4Strategy()
    p1, p2, p3 = s.mode_params(mode)
    assert (p1, p2, p3) == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
    assert s.decode_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(main, sub)) == mode
    assert px4_custom_mode(6) == 6 << 16


def test_ardupilot_copter_modes():
    s = ArduCopterStrategy()
    assert s.mode_params("GUIDED") == (1.0, 4.0, 0.0)
    assert s.decode_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == "GUIDED"
    assert s.decode_mode(0, 17) == "BRAKE"
    assert s.decode_mode(0, 99) == "MODE99"
    with pytest.raises(ValueError, match="no mode 'OFFBOARD'"):
        s.mode_params("OFFBOARD")
    with pytest.raises(ValueError, match="PX4 has no mode 'GUIDED'"):
        PX4Strategy().mode_params("GUIDED")


def test_type_masks():
    ap = ArduCopterStrategy()
    assert ap.type_mask(True, False, False, False) == 3576
    assert ap.type_mask(False, True, False, False) == 3527
    assert ap.type_mask(True, True, False, False) == 3520
    assert ap.type_mask(True, True, True, False) == 3072
    with pytest.raises(ValueError, match="ArduPilot Copter does not follow a acceleration setpoint"):
        ap.type_mask(False, False, True, False)
    px4 = PX4Strategy()
    assert px4.type_mask(False, False, True, False) == 3135
    assert px4.type_mask(True, True, True, True) == 3072 - 1024  # yaw used
    with pytest.raises(ValueError, match="velocity\\+acceleration"):
        px4.type_mask(False, True, True, False)


def test_param_encodings():
    px4, ap = PX4Strategy(), ArduCopterStrategy()
    i32 = M.MAV_PARAM_TYPE_INT32
    raw = px4.encode_param(3, i32)
    assert struct.pack("<f", raw) == struct.pack("<i", 3)  # PX4: bytewise
    assert px4.decode_param(raw, i32) == 3
    assert px4.encode_param(2.5, M.MAV_PARAM_TYPE_REAL32) == 2.5
    assert ap.encode_param(3, i32) == 3.0  # ArduPilot: cast
    assert ap.decode_param(2.9999, i32) == 3.0


# ---------------------------------------------------------------- alignment math
def test_origin_from_global_recovers_spawn_offsets():
    home = (47.397742, 8.545594, 488.0)
    spawns = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [2.0, -3.5, 0.5], [-250.0, 1200.0, 3.0]])
    local_enu = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-1.0, 0.5, 10.0], [3.0, 3.0, 3.0]])
    lla = ned_offset_to_geodetic(*home, enu_to_ned(spawns + local_enu))
    lla[:, :2] = np.round(lla[:, :2] * 1e7) / 1e7   # GLOBAL_POSITION_INT quantisation
    lla[:, 2] = np.round(lla[:, 2] * 1e3) / 1e3
    for i in range(len(spawns)):
        origin = origin_from_global(home, lla[i], enu_to_ned(local_enu[i]))
        assert np.allclose(origin, spawns[i], atol=0.02)


# ---------------------------------------------------------------- link against a scripted responder
class FakeAutopilot:
    """Answers on a UDP socket as system `sysid`: heartbeats on request, scripted COMMAND_ACKs."""

    def __init__(self, port, sysids=(1,), autopilot=M.MAV_AUTOPILOT_PX4, ack=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", port)
        self.mavs = {s: M.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids}
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.autopilot = autopilot
        self.ack = ack or (lambda sysid, m: M.MAV_RESULT_ACCEPTED)
        self.received = []
        self.params = {"MIS_TAKEOFF_ALT": (2.5, M.MAV_PARAM_TYPE_REAL32), "COM_OBL_RC_ACT": (0, M.MAV_PARAM_TYPE_INT32)}
        self.params_frozen = False   # True: answer every PARAM_SET with the value kept
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def send(self, sysid, msg):
        self.sock.sendto(msg.pack(self.mavs[sysid]), self.dest)
        self.mavs[sysid].seq = (self.mavs[sysid].seq + 1) % 256

    def heartbeat(self, sysid=None):
        for s in ([sysid] if sysid else self.mavs):
            self.send(s, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, self.autopilot,
                                                     M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(3), 3, 3))

    def _run(self):
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            for m in self.parser.parse_buffer(data) or []:
                self.received.append(m)
                tgt = getattr(m, "target_system", 0)
                if tgt not in self.mavs:
                    continue
                if m.get_type() == "COMMAND_LONG":
                    res = self.ack(tgt, m)
                    if res is not None:
                        self.send(tgt, M.MAVLink_command_ack_message(m.command, res, 0, 0, 255, 190))
                elif m.get_type() == "PARAM_REQUEST_READ":
                    name = m.param_id
                    v, t = self.params[name]
                    raw = PX4Strategy().encode_param(v, t)
                    self.send(tgt, M.MAVLink_param_value_message(name.encode(), raw, t, len(self.params), 0))
                elif m.get_type() == "PARAM_SET":
                    if not self.params_frozen:
                        self.params[m.param_id] = (PX4Strategy().decode_param(m.param_value, m.param_type),
                                                   m.param_type)
                    v, t = self.params[m.param_id]
                    self.send(tgt, M.MAVLink_param_value_message(m.param_id.encode(), PX4Strategy().encode_param(v, t),
                                                                 t, len(self.params), 0))

    def close(self):
        self._stop.set()
        self.thread.join(1)
        self.sock.close()


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def rig():
    made = []

    def make(cfg=LinkConfig(command_timeout_s=0.2, command_retries=2), **kw):
        port = _free_port()
        conn = MavConnection(f"udpin:127.0.0.1:{port}", cfg)
        fake = FakeAutopilot(port, **kw)
        made.append((conn, fake))
        return conn, fake
    yield make
    for conn, fake in made:
        fake.close()
        conn.close()


def _linked(conn, fake, sysid=1):
    link = conn.vehicle(sysid)
    for _ in range(50):
        fake.heartbeat(sysid)
        try:
            link.wait_heartbeat(0.05)
            return link
        except Exception:
            continue
    raise AssertionError("no heartbeat")


def test_command_denied_names_vehicle_command_and_result(rig):
    conn, fake = rig(ack=lambda s, m: M.MAV_RESULT_DENIED)
    link = _linked(conn, fake)
    with pytest.raises(CommandError, match=r"vehicle 1: MAV_CMD_COMPONENT_ARM_DISARM failed: DENIED") as ei:
        link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert (ei.value.sysid, ei.value.result) == (1, "DENIED")
    assert link.stats.command_failures == 1


def test_command_timeout_retries_with_confirmation(rig):
    conn, fake = rig(ack=lambda s, m: None)   # never answers
    link = _linked(conn, fake)
    with pytest.raises(CommandError, match=r"vehicle 1: MAV_CMD_NAV_LAND failed: TIMEOUT \(no COMMAND_ACK after 3"):
        link.command(M.MAV_CMD_NAV_LAND)
    sent = [m for m in fake.received if m.get_type() == "COMMAND_LONG"]
    assert [m.confirmation for m in sent] == [0, 1, 2]
    assert link.stats.command_retries == 2


def test_command_acked_after_a_lost_first_attempt(rig):
    conn, fake = rig(ack=lambda s, m: None if m.confirmation == 0 else M.MAV_RESULT_ACCEPTED)
    link = _linked(conn, fake)
    link.command(M.MAV_CMD_DO_SET_MODE, [1, 6, 0])
    assert link.stats.command_retries == 1 and link.stats.command_failures == 0


def _chunked_statustext(fake, sysid, text, text_id=7):
    """Send text as PX4/ArduPilot do: 50-character STATUSTEXT chunks sharing one id."""
    chunks = [text[k:k + 50] for k in range(0, len(text), 50)]
    for seq, chunk in enumerate(chunks):
        fake.send(sysid, M.MAVLink_statustext_message(M.MAV_SEVERITY_CRITICAL, chunk.encode(), text_id, seq))


def test_temporarily_rejected_is_asked_again_until_accepted(rig, monkeypatch):
    monkeypatch.setattr("bridge.link.BUSY_BACKOFF_S", 0.05)
    answers = iter([M.MAV_RESULT_TEMPORARILY_REJECTED] * 3 + [M.MAV_RESULT_ACCEPTED])
    conn, fake = rig(ack=lambda s, m: next(answers))
    link = _linked(conn, fake)
    link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    sent = [m for m in fake.received if m.get_type() == "COMMAND_LONG"]
    assert len(sent) == 4 and link.stats.command_failures == 0
    assert sum(ev.name == "busy" for ev in link.events) == 3


def test_temporarily_rejected_past_the_busy_time_fails_with_the_vehicles_whole_reason(rig, monkeypatch):
    monkeypatch.setattr("bridge.link.BUSY_BACKOFF_S", 0.05)
    reason = "Preflight Fail: vertical velocity unstable, wait for the estimator to settle"   # > 50 chars

    def ack(sysid, m):
        _chunked_statustext(fake, sysid, reason)
        return M.MAV_RESULT_TEMPORARILY_REJECTED
    conn, fake = rig(cfg=LinkConfig(command_timeout_s=0.2, command_retries=2, busy_retry_s=0.3), ack=ack)
    link = _linked(conn, fake)
    t0 = time.monotonic()
    with pytest.raises(CommandError, match="TEMPORARILY_REJECTED") as ei:
        link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert time.monotonic() - t0 < 2.0
    assert reason in str(ei.value)   # reassembled from its two chunks, not a fragment


def test_denied_ends_at_once_with_a_reason_sent_just_after_the_ack(rig):
    conn, fake = rig(ack=lambda s, m: M.MAV_RESULT_DENIED)
    link = _linked(conn, fake)
    orig = fake.ack

    def ack_then_text(sysid, m):
        threading.Timer(0.05, _chunked_statustext, (fake, sysid, "Arming denied: throttle not zero")).start()
        return orig(sysid, m)
    fake.ack = ack_then_text
    with pytest.raises(CommandError, match="DENIED.*Arming denied: throttle not zero"):
        link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert len([m for m in fake.received if m.get_type() == "COMMAND_LONG"]) == 1


def test_a_resend_refused_because_the_first_copy_acted_counts_as_done(rig):
    # ArduCopter: the first NAV_TAKEOFF's ACK is late, the resend is answered FAILED while it climbs
    climbing = threading.Event()

    def ack(sysid, m):
        if m.confirmation == 0:
            threading.Timer(0.1, climbing.set).start()
            return None
        return M.MAV_RESULT_FAILED
    conn, fake = rig(ack=ack)
    link = _linked(conn, fake)
    link.command(M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, 0, 0, 2.0], confirmed=climbing.is_set)
    assert link.stats.command_failures == 0
    with pytest.raises(CommandError, match="FAILED"):   # refused and never seen acting: a failure
        link.command(M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, 0, 0, 2.0], confirmed=lambda: False)


def test_param_set_waits_out_a_late_answer_with_the_old_value_and_names_a_real_refusal(rig):
    conn, fake = rig()
    link = _linked(conn, fake)
    assert link.get_param("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
    stale = M.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", 2.5, M.MAV_PARAM_TYPE_REAL32, 2, 0)
    fake.send(1, stale)   # e.g. PX4's late answer to a resent read, arriving as the write goes out
    assert link.set_param("MIS_TAKEOFF_ALT", 4.0) == pytest.approx(4.0)
    # a vehicle that answers every write with its old value refused it
    fake.params_frozen = True
    with pytest.raises(CommandError, match=r"PARAM_SET MIS_TAKEOFF_ALT=6.0 failed: REJECTED \(the vehicle kept 4.0"):
        link.set_param("MIS_TAKEOFF_ALT", 6.0)


def test_params_px4_bytewise(rig):
    conn, fake = rig()
    link = _linked(conn, fake)
    assert link.get_param("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
    assert link.get_param("COM_OBL_RC_ACT") == 0
    assert link.set_param("COM_OBL_RC_ACT", 2) == 2
    assert fake.params["COM_OBL_RC_ACT"] == (2, M.MAV_PARAM_TYPE_INT32)
    with pytest.raises(ValueError, match="1-16 ASCII"):
        link.get_param("A_NAME_THAT_IS_TOO_LONG")


def test_demux_by_sysid_and_bad_frames_counted(rig):
    conn, fake = rig(sysids=(3, 4))
    l3, l4 = _linked(conn, fake, 3), _linked(conn, fake, 4)
    fake.send(4, M.MAVLink_local_position_ned_message(1500, 1.0, 2.0, -3.0, 0, 0, 0))
    l4.wait_until(lambda t: t.clock_s == 1.5, 2.0, "position")
    assert np.allclose(l4.telemetry().pos_enu, [2.0, 1.0, 3.0])
    assert math.isnan(l3.telemetry().pos_ned[0])
    # garbage and a frame with a broken CRC from vehicle 3's address
    good = M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(fake.mavs[3])
    bad = good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]])
    before = l3.stats.received   # read before sending: the heartbeat may arrive at once
    fake.sock.sendto(bad, fake.dest)
    fake.sock.sendto(os.urandom(40), fake.dest)
    fake.heartbeat(3)
    l3.wait_until(lambda t: l3.stats.received > before, 2.0, "the next heartbeat")
    assert l3.stats.bad + l4.stats.bad + conn.bad_frames >= 1
    # commands reach only the addressed vehicle
    l4.command(M.MAV_CMD_NAV_LAND)
    assert {m.target_system for m in fake.received if m.get_type() == "COMMAND_LONG"} == {4}


def test_unsupported_autopilot_on_the_link(rig):
    conn, fake = rig(autopilot=M.MAV_AUTOPILOT_GENERIC)
    link = conn.vehicle(1)
    fake.heartbeat(1)
    with pytest.raises(UnsupportedAutopilot, match="vehicle 1: autopilot MAV_AUTOPILOT_GENERIC"):
        for _ in range(50):
            fake.heartbeat(1)
            try:
                link.wait_heartbeat(0.05)
            except UnsupportedAutopilot:
                raise
            except Exception:
                continue


def test_setpoint_frames_ned_and_masks(rig):
    conn, fake = rig()
    link = _linked(conn, fake)
    link.send_setpoint(pos_enu=[1.0, 2.0, 3.0], vel_enu=[0.5, 0.0, -1.0])
    with pytest.raises(ValueError, match="setpoint vel_enu must be 3 finite numbers"):
        link.send_setpoint(pos_enu=[1, 2, 3], vel_enu=[0, math.nan, 0])
    for _ in range(100):
        sps = [m for m in fake.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        if sps:
            break
        threading.Event().wait(0.01)
    m = sps[0]
    assert (m.x, m.y, m.z, m.vx, m.vy, m.vz) == (2.0, 1.0, -3.0, 0.0, 0.5, 1.0)
    assert m.type_mask == 3520 and m.coordinate_frame == M.MAV_FRAME_LOCAL_NED and m.target_system == 1
    link.stop_streaming()


def test_heartbeat_timeout_marks_lost_then_regained():
    port = _free_port()
    cfg = LinkConfig(heartbeat_timeout_s=0.3)
    with MavConnection(f"udpin:127.0.0.1:{port}", cfg) as conn:
        fake = FakeAutopilot(port)
        try:
            link = _linked(conn, fake)
            link.wait_until(lambda t: t.lost, 3.0, "lost")     # no more heartbeats from the fake
            fake.heartbeat(1)
            link.wait_until(lambda t: not t.lost, 3.0, "regained")
            assert [e.name for e in link.events if e.name in ("lost", "regained")] == ["lost", "regained"]
        finally:
            fake.close()


def test_sample_ring_lookup_wraparound_reorder_and_reboot():
    from bridge.stats import SampleRing
    ring = SampleRing(1, size=8)
    assert ring.at(1.0) is None
    for k in range(20):                       # wraps: keeps k = 12..19, clocks 1.60 .. 1.95
        ring.append(1.0 + 0.05 * k, (k,))
    assert ring.at(1.6)[1] == 12
    # between samples: interpolated (also across the ring's physical end: k = 15 -> 16)
    assert ring.at(1.625)[1] == pytest.approx(12.5) and ring.at(1.65)[1] == pytest.approx(13)
    assert ring.at(1.775)[1] == pytest.approx(15.5) and ring.at(1.775)[0] == pytest.approx(1.775)
    assert ring.at(1.949)[1] == pytest.approx(18.98) and ring.at(1.951)[1] == 19 and ring.at(99.0)[1] == 19
    assert ring.at(1.59) is None              # older than anything kept
    ring.append(1.9, (-1,))                   # a reordered (older) sample is dropped
    assert ring.dropped == 1 and ring.at(99.0)[1] == 19
    ring.append(0.1, (7,))                    # the clock went back by > 1 s: a reboot
    assert ring.at(0.1)[1] == 7 and ring.at(1.7) is not None and ring.at(1.7)[1] == 7
    ring.append(2.5, (9,))                    # 2.4 s later: a telemetry gap is held, not bridged
    assert ring.at(1.3)[1] == 7 and ring.at(2.5)[1] == 9


def test_prearm_verdict_per_dialect_and_only_in_modes_that_arm():
    px4, ap = PX4Strategy(), ArduCopterStrategy()
    # PX4 v1.15 SITL sets PREARM_CHECK in health only; MAVLink's rule (ArduPilot) needs present too
    assert px4.prearm_ok(present=False, healthy=True) is True
    assert px4.prearm_ok(present=False, healthy=False) is False
    assert ap.prearm_ok(present=False, healthy=False) is None
    assert ap.prearm_ok(present=True, healthy=False) is False

    class Tel:
        def __init__(self, mode, ok, armed=False):
            self.mode, self.prearm_ok, self.armed = mode, ok, armed
    assert ap.prearm_blocks(Tel("GUIDED", False))
    assert not ap.prearm_blocks(Tel("LAND", False))     # after a flight: engage switches to GUIDED first
    assert not ap.prearm_blocks(Tel("GUIDED", None)) and not ap.prearm_blocks(Tel("GUIDED", False, armed=True))
    assert px4.prearm_blocks(Tel("POSCTL", False)) and not px4.prearm_blocks(Tel("AUTO.LAND", False))

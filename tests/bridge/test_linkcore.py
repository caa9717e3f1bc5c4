"""The link core both transports share, against a scripted transport (no network): the telemetry
cache and its events, loss, the vehicle clock, setpoint validation and bookkeeping, the keepalive
carry along the feed-forward (closed-form cases), and the strategies' sequences on the core."""
import math
import threading

import pytest
from pymavlink.dialects.v20 import common as M

from bridge.errors import LinkError, LinkTimeout
from bridge.linkcore import KEEPALIVE_CARRY_MAX_S, LinkConfig, LinkCore, Setpoint
from contracts.constants import px4_custom_mode

NAN3 = (math.nan,) * 3


# ---------------------------------------------------------------- keepalive carry
def test_carried_setpoint_moves_along_its_feed_forward():
    sp = Setpoint(mask=0, pos=(1.0, 2.0, -5.0), vel=(2.0, 0.0, -1.0), acc=(0.0, 1.0, 0.0), yaw=0.3)
    c = sp.carried(0.2)
    # p + (v + a t / 2) t and v + a t
    assert c.pos == pytest.approx((1.4, 2.02, -5.2))
    assert c.vel == pytest.approx((2.0, 0.2, -1.0))
    assert c.acc == sp.acc and c.yaw == sp.yaw and c.mask == sp.mask


def test_carry_stops_at_its_limit_and_holds():
    sp = Setpoint(mask=0, pos=(0.0, 0.0, -5.0), vel=(4.0, 0.0, 0.0), acc=NAN3)
    held = sp.carried(10.0)
    assert held.pos == pytest.approx((4.0 * KEEPALIVE_CARRY_MAX_S, 0.0, -5.0))
    assert held.vel == (0.0, 0.0, 0.0)
    assert all(math.isnan(a) for a in held.acc)   # not given stays not given


def test_setpoints_without_position_or_velocity_are_resent_as_they_are():
    vel_only = Setpoint(mask=0, vel=(1.0, 0.0, 0.0))
    pos_only = Setpoint(mask=0, pos=(1.0, 0.0, -2.0))
    assert vel_only.carried(0.3) is vel_only
    assert pos_only.carried(0.3) is pos_only


# ---------------------------------------------------------------- a scripted transport
class ScriptedLink(LinkCore):
    """The core with a transport that records what it was asked to do; frames are fed by hand."""

    def __init__(self, cfg=LinkConfig(heartbeat_timeout_s=0.5), streams_on_offboard=False):
        super().__init__(cfg, 1, "vehicle 1")
        self.sent, self.calls = [], []
        self.streams_on_offboard = streams_on_offboard   # MAVSDK: entering offboard streams first
        self._mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parser = M.MAVLink(None)

    endpoint_url = "scripted"

    def feed(self, msg):
        """msg as it comes off the wire (packed, parsed: with a header and a sequence number)."""
        frame = self._parser.parse_char(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        with self._cv:
            self._frame(frame, self.now)
            {"HEARTBEAT": self._on_heartbeat, "STATUSTEXT": self._on_statustext,
             "SYS_STATUS": self._on_sys_status_health}.get(
                frame.get_type(), lambda m: None)(frame)
            self._cv.notify_all()
        return frame

    now = 100.0

    def heartbeat(self, armed=False, autopilot=M.MAV_AUTOPILOT_PX4, main=3):
        flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.feed(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, flags, px4_custom_mode(main), 3, 3))

    def position(self, clock_s, pos_ned, vel_ned=(0.0, 0.0, 0.0)):
        with self._cv:
            self._pos_clock = clock_s
            self._set_position(clock_s, pos_ned, vel_ned)
            self._set_attitude(clock_s, 0.0, 0.0, 0.0)
            self._cv.notify_all()

    def _transmit_setpoint(self, sp, yaw_given):
        self.sent.append((sp, yaw_given))

    def _takeoff(self, strategy, alt_m):
        self.calls.append(("takeoff", alt_m))
        tel = self.telemetry()
        # climbs a moment later, as a vehicle does
        threading.Timer(0.05, self.position, (tel.clock_s, tel.pos_ned + [0.0, 0.0, -alt_m])).start()

    def enter_offboard(self, timeout_s=10.0):
        self.calls.append("enter_offboard")
        if self.streams_on_offboard and not self.streaming:
            self.hold_here()
        with self._cv:
            self._mode = self._require_strategy().offboard_mode

    def arm(self, timeout_s=5.0):
        self.calls.append("arm")
        with self._cv:
            self._armed = True

    def hold_here(self):
        self.calls.append("hold_here")
        super().hold_here()


def test_heartbeat_chooses_the_strategy_and_armed_and_mode_changes_are_events():
    link = ScriptedLink()
    with pytest.raises(LinkError, match="vehicle 1: no HEARTBEAT heard yet"):
        link.send_setpoint(pos_enu=[0.0, 0.0, 1.0])
    link.heartbeat()
    link.heartbeat()
    link.heartbeat(armed=True, main=6)
    tel = link.telemetry()
    assert link.wait_heartbeat(0.1).name == "PX4" and tel.autopilot == "PX4"
    assert tel.armed and tel.mode == "OFFBOARD"
    assert [(e.name, e.detail) for e in link.events] == [
        ("heartbeat", "PX4"), ("mode", "POSCTL"), ("armed", ""), ("mode", "OFFBOARD")]
    assert link.stats.received == 3 and link.stats.lost == 0


def test_critical_sensors_reported_unhealthy_are_failing_and_changes_are_events():
    link = ScriptedLink()
    link.heartbeat()
    baro, mag, flow = (M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, M.MAV_SYS_STATUS_SENSOR_3D_MAG,
                       M.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW)
    sensors = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | baro | mag | flow

    def status(present, enabled, health):
        link.feed(M.MAVLink_sys_status_message(present, enabled, health, 0, 12000, 0, 90, 0, 0, 0, 0, 0, 0))

    status(sensors, sensors, sensors)
    assert link.sensors_failing == () and link.telemetry().sensors_failing == ()
    status(sensors, sensors, sensors & ~baro & ~mag & ~flow)    # optical flow is not critical
    assert link.sensors_failing == ("compass", "barometer")
    status(sensors, sensors & ~mag, sensors & ~mag)              # a disabled sensor is not failing
    status(sensors, sensors, sensors)
    assert [(e.name, e.detail) for e in link.events if e.name.startswith("sensors")] == [
        ("sensors_failing", "compass, barometer"), ("sensors_healthy", "")]


def test_an_unsupported_autopilot_is_kept_for_the_waits():
    link = ScriptedLink()
    link.heartbeat(autopilot=M.MAV_AUTOPILOT_GENERIC)
    with pytest.raises(ValueError, match="vehicle 1: autopilot MAV_AUTOPILOT_GENERIC is not supported"):
        link.wait_heartbeat(0.1)
    assert link.events[-1].name == "unsupported"


def test_frames_lost_by_sequence_number_and_a_reboot_from_the_clock():
    link = ScriptedLink()
    link.feed(M.MAVLink_attitude_message(50_000, 0, 0, 0, 0, 0, 0))
    link._mav.seq += 3                                       # three frames never arrive
    link.feed(M.MAVLink_attitude_message(50_100, 0, 0, 0, 0, 0, 0))
    assert link.stats.lost == 3 and link.telemetry().clock_s == pytest.approx(50.1)
    link.feed(M.MAVLink_attitude_message(2_000, 0, 0, 0, 0, 0, 0))   # the clock went back 48 s
    assert link.events[-1].name == "reboot" and link.telemetry().clock_s == pytest.approx(2.0)


def test_lost_after_the_heartbeat_timeout_then_regained_and_listeners_told():
    link = ScriptedLink()
    cv = threading.Condition()
    told = []
    link.add_listener(cv)
    link._check_lost(1e9)                                    # never heard: not lost
    assert not link.lost
    link.heartbeat()
    hb = link._last_hb
    waiter = threading.Thread(target=lambda: (cv.acquire(), told.append(cv.wait(2.0)), cv.release()))
    waiter.start()
    threading.Event().wait(0.1)
    link._check_lost(hb + 0.4)
    assert not link.lost
    link._check_lost(hb + 0.6)
    waiter.join()
    assert link.lost and told == [True] and link.telemetry().lost
    link.heartbeat()
    assert not link.lost
    assert [e.name for e in link.events if e.name in ("lost", "regained")] == ["lost", "regained"]


def test_landed_state_changes_are_events():
    link = ScriptedLink()
    for state in (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_TAKEOFF,
                  M.MAV_LANDED_STATE_IN_AIR, 7):
        link._set_landed(state)
    assert [e.name for e in link.events] == ["landed", "takeoff", "in_air", "undefined"]
    assert link.telemetry().landed_state == "UNDEFINED"


def test_setpoints_validated_in_enu_sent_in_ned_with_the_strategys_mask():
    link = ScriptedLink()
    link.heartbeat()
    with pytest.raises(ValueError, match="vehicle 1: setpoint vel_enu must be 3 finite numbers"):
        link.send_setpoint(pos_enu=[0.0, 0.0, 1.0], vel_enu=[0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="PX4 does not follow a position\\+acceleration setpoint"):
        link.send_setpoint(pos_enu=[0.0, 0.0, 1.0], acc_enu=[0.0, 0.0, 0.0])
    assert not link.streaming and link.sent == []
    link.send_setpoint(pos_enu=[1.0, 2.0, 3.0], vel_enu=[0.5, 0.0, 0.0], yaw=0.0)
    (sp, yaw_given), = link.sent
    assert sp.pos == (2.0, 1.0, -3.0) and sp.vel == (0.0, 0.5, -0.0) and all(math.isnan(a) for a in sp.acc)
    assert sp.mask == 3520 - 1024 and yaw_given   # pos+vel (3520 ignores yaw), yaw used: bit 10 clear
    assert sp.yaw == pytest.approx(math.pi / 2)              # ENU east = NED 90 deg
    assert link.streaming and link.stats.setpoints == 1


def test_setpoint_gap_and_the_stream_start_on_the_vehicle_clock():
    link = ScriptedLink()
    link.heartbeat()
    with pytest.raises(LinkError, match="no setpoint stream running"):
        link.wait_setpoint_stream(1.0, 0.1)
    link.position(10.0, (0.0, 0.0, 0.0))
    link.feed(M.MAVLink_attitude_message(10_000, 0, 0, 0, 0, 0, 0))
    link.send_setpoint(pos_enu=[0.0, 0.0, 1.0])
    threading_wait(0.15)
    link.send_setpoint(pos_enu=[0.0, 0.0, 1.0])
    assert link.stats.max_setpoint_gap_s >= 0.15
    link.reset_setpoint_gap()
    link.send_setpoint(pos_enu=[0.0, 0.0, 1.0])               # the first after a reset is no gap
    assert link.stats.max_setpoint_gap_s == 0.0
    with pytest.raises(LinkTimeout, match="1 s of setpoint streaming not reached"):
        link.wait_setpoint_stream(1.0, 0.1)
    link.feed(M.MAVLink_attitude_message(11_000, 0, 0, 0, 0, 0, 0))   # 1 s of vehicle time later
    link.wait_setpoint_stream(1.0, 0.1)
    link.stop_streaming()
    assert not link.streaming


def threading_wait(s):
    threading.Event().wait(s)


def test_samples_by_vehicle_clock_and_the_snapshot():
    link = ScriptedLink()
    link.position(1.0, (1.0, 2.0, -3.0), (0.1, 0.2, -0.3))
    link.position(1.02, (1.2, 2.0, -3.0), (0.1, 0.2, -0.3))
    pos, vel, tilt, clock = link.sample_at(1.01)
    assert pos == pytest.approx([2.0, 1.1, 3.0]) and vel == pytest.approx([0.2, 0.1, 0.3])
    assert tilt == 0.0 and clock == pytest.approx(1.01)
    assert link.pos_clock_s == 1.02 and link.telemetry().pos_enu == pytest.approx([2.0, 1.2, 3.0])
    assert all(math.isnan(v) for v in link.sample_at(0.5)[0])    # nothing that old
    assert math.isnan(link.battery_fraction)


def test_takeoff_altitude_is_checked_before_the_transport_sees_it():
    link = ScriptedLink()
    link.heartbeat()
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="takeoff altitude must be a positive number"):
            link.takeoff(bad)
    assert link.calls == []


@pytest.mark.parametrize("streams_on_offboard", [False, True], ids=["pymavlink-like", "mavsdk-like"])
def test_ardupilot_engage_through_the_core(streams_on_offboard):
    """GUIDED, arm, take-off, hold: and a transport that streams to enter GUIDED streams the
    take-off point before the take-off, not the ground."""
    link = ScriptedLink(streams_on_offboard=streams_on_offboard)
    link.heartbeat(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    link.position(5.0, (0.0, 0.0, 0.0))
    link.engage(takeoff_alt_m=2.0, timeout_s=1.0)
    expected = ["enter_offboard", "arm", ("takeoff", 2.0), "hold_here"]
    if streams_on_offboard:
        expected.insert(1, "hold_here")
        assert [sp.pos for sp, _ in link.sent] == [(0.0, 0.0, -0.0), (0.0, 0.0, -2.0), (0.0, 0.0, -2.0)]
    else:
        assert [sp.pos for sp, _ in link.sent] == [(0.0, 0.0, -2.0)]   # hold_here after the climb
    assert link.calls == expected
    assert link.telemetry().mode == "GUIDED" and link.telemetry().armed

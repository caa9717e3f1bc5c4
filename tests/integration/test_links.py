"""Both link backends against real sim-vehicle processes over loopback, both personas.

Waits are bounded in wall time but conditioned on telemetry (the vehicle's clock), never on sleeps.
"""
import math

import numpy as np
import pytest

from bridge.errors import CommandError
from bridge.link import MavConnection, connect, mavlink
from bridge.linkapi import PARAMS
from bridge.linkcore import LinkConfig
from bridge.tlog import TlogWriter, direction_of, read_tlog, vehicle_of

BACKENDS = ["pymavlink", "mavsdk"]
PERSONAS = ["px4", "ardupilot"]
SPEEDUP = 5.0


def open_link(backend, url, sysid=1, tlog=None):
    if backend == "mavsdk":
        from bridge.mavsdk_link import MavsdkLink
        return MavsdkLink(url, tlog=tlog, timeout_s=10.0)
    return connect(url, sysid, tlog=tlog, timeout_s=10.0)


def close_link(link):
    (link.conn if hasattr(link, "conn") else link).close()


@pytest.fixture
def link_factory():
    opened = []

    def make(backend, url, sysid=1, tlog=None):
        link = open_link(backend, url, sysid, tlog)
        opened.append(link)
        return link
    yield make
    for link in opened:
        close_link(link)


def wait_vehicle_s(link, seconds, what="vehicle time"):
    c0 = link.telemetry().clock_s
    link.wait_until(lambda t: t.clock_s - c0 >= seconds, 10 + 2 * seconds / SPEEDUP, what)


@pytest.mark.slow   # a flight (take-off, setpoint, hover, landing) per backend x persona
@pytest.mark.parametrize("persona", PERSONAS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_fly_sequence(sim_vehicle, link_factory, tmp_path, backend, persona):
    sim = sim_vehicle(count=1, persona=persona, speedup=SPEEDUP)
    tlog = TlogWriter(tmp_path / "flight.tlog")
    link = link_factory(backend, f"udpin:127.0.0.1:{sim.send_port(0)}", tlog=tlog)
    strategy = link.wait_heartbeat(5)
    assert strategy.name == {"px4": "PX4", "ardupilot": "ArduPilot Copter"}[persona]
    link.request_streams()
    tel = link.wait_until(lambda t: strategy.is_ready(t) and t.landed_state != "UNDEFINED", 10,
                          "a position fix and a landed state")
    assert not tel.armed and tel.landed_state == "ON_GROUND"
    assert np.allclose(tel.pos_enu, 0.0, atol=0.05)

    link.engage(takeoff_alt_m=1.5, timeout_s=20)
    tel = link.telemetry()
    assert tel.armed and tel.mode == strategy.offboard_mode

    target = np.array([1.5, 1.0, 2.0])
    c0 = tel.clock_s
    reached = None
    while link.telemetry().clock_s - c0 < 15.0:      # 15 s of vehicle time at most
        link.send_setpoint(pos_enu=target, vel_enu=[0.0, 0.0, 0.0])
        wait_vehicle_s(link, 0.05)
        tel = link.telemetry()
        if np.linalg.norm(tel.pos_enu - target) < 0.15 and np.linalg.norm(tel.vel_enu) < 0.2:
            reached = tel.clock_s - c0
            break
    assert reached is not None, f"setpoint not reached: at {link.telemetry().pos_enu}"
    c1 = link.telemetry().clock_s
    while link.telemetry().clock_s - c1 < 1.0:       # then hover there
        link.send_setpoint(pos_enu=target, vel_enu=[0.0, 0.0, 0.0])
        wait_vehicle_s(link, 0.05)
    tel = link.telemetry()
    assert np.linalg.norm(tel.pos_enu - target) < 0.1 and tel.tilt < 0.05

    link.land()
    link.wait_until(lambda t: not t.armed, 30, "disarmed after landing")
    assert link.telemetry().pos_enu[2] == pytest.approx(0.0, abs=0.1)
    names = [e.name for e in link.events]
    for expected in ("armed", "in_air", "disarmed"):
        assert expected in names
    assert any(e.name == "mode" and e.detail == strategy.offboard_mode for e in link.events)
    stats = link.stats.as_dict()
    assert stats["received"] > 100 and stats["bad"] == 0 and stats["command_failures"] == 0
    close_link(link)
    tlog.close()

    # the session's tlog through pymavlink's reader: both directions, this vehicle
    recs = list(read_tlog(tmp_path / "flight.tlog"))
    ins = [r for r in recs if direction_of(r.msg) == "in"]
    outs = [r for r in recs if direction_of(r.msg) == "out"]
    assert {vehicle_of(r.msg) for r in ins} == {1}
    assert sum(r.msg.get_type() == "LOCAL_POSITION_NED" for r in ins) > 50
    assert any(r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and r.msg.target_system == 1 for r in outs)
    assert any(r.msg.get_type() == "COMMAND_LONG" for r in outs)
    assert all(recs[k].t <= recs[k + 1].t + 0.05 for k in range(len(recs) - 1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_land_refused_on_the_ground_names_vehicle_and_result(sim_vehicle, link_factory, backend):
    sim = sim_vehicle(count=2, persona="px4", speedup=SPEEDUP)
    link = link_factory(backend, f"udpin:127.0.0.1:{sim.send_port(1)}", sysid=2)
    link.wait_heartbeat(5)
    with pytest.raises(CommandError, match=r"(?i)vehicle 2: .*land.* failed: DENIED") as ei:
        link.land()
    assert ei.value.sysid == 2 and ei.value.result == "DENIED"


@pytest.mark.parametrize("persona,mode", [("px4", "AUTO.LAND"), ("ardupilot", "RTL")])
def test_arming_refused_names_vehicle_denied_and_reason(sim_vehicle, link_factory, persona, mode):
    sim = sim_vehicle(count=1, persona=persona, speedup=SPEEDUP)
    link = link_factory("pymavlink", f"udpin:127.0.0.1:{sim.send_port(0)}")
    link.wait_heartbeat(5)
    link.set_mode(mode)
    with pytest.raises(CommandError, match=r"vehicle 1: MAV_CMD_COMPONENT_ARM_DISARM failed: DENIED "
                                           r"\(vehicle said: 'Arming denied: mode .* not armable'\)"):
        link.arm()


def test_unsupported_command_and_param_round_trip(sim_vehicle, link_factory):
    sim = sim_vehicle(count=1, persona="px4", speedup=SPEEDUP)
    link = link_factory("pymavlink", f"udpin:127.0.0.1:{sim.send_port(0)}")
    link.wait_heartbeat(5)
    with pytest.raises(CommandError, match="vehicle 1: MAV_CMD_DO_SET_SERVO failed: UNSUPPORTED"):
        link.command(mavlink.MAV_CMD_DO_SET_SERVO, [1, 1500])
    assert link.get_param("COM_OBL_RC_ACT") == 0            # INT32, PX4 bytewise
    assert link.set_param("COM_OBL_RC_ACT", 4) == 4
    assert link.get_param("COM_OBL_RC_ACT") == 4
    assert link.set_param("MIS_TAKEOFF_ALT", 3.25) == pytest.approx(3.25)


def test_a_stream_arriving_at_its_rate_confirms_set_message_interval_without_its_ack(sim_vehicle, request):
    """Every COMMAND_ACK lost (a lossy link at its worst): the stream's own frames at the asked
    rate, on the vehicle's clock, confirm the request; no resend. A rate the vehicle does not
    reach (its physics runs at 250 Hz), or a stream without a clock stamp, still needs the ACK:
    each times out after its retries."""
    sim = sim_vehicle(count=1, persona="ardupilot", speedup=SPEEDUP)     # streams nothing until asked
    # one resend, not three: the two requests that must time out wait out every attempt, with the
    # round trip's back-off doubling from one to the next (3 retries: 15 s of the test's 18 s); the
    # one that must succeed does so on its first attempt (no retry, asserted below)
    link = connect(f"udpin:127.0.0.1:{sim.send_port(0)}", 1, cfg=LinkConfig(command_retries=1), timeout_s=10.0)
    request.addfinalizer(link.conn.close)
    link.wait_heartbeat(5)
    handle = link._handle
    link._handle = lambda m: None if m.get_type() == "COMMAND_ACK" else handle(m)
    link.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0)
    assert link.stats.command_retries == 0
    assert math.isfinite(link.telemetry().roll)
    with pytest.raises(CommandError, match="MAV_CMD_SET_MESSAGE_INTERVAL failed: TIMEOUT"):
        link.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1000.0)
    with pytest.raises(CommandError, match="MAV_CMD_SET_MESSAGE_INTERVAL failed: TIMEOUT"):
        link.set_message_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0)


@pytest.mark.parametrize("persona,int_param,float_param", [("px4", ("COM_OBL_RC_ACT", 4), ("MPC_XY_VEL_MAX", 3.5)),
                                                            ("ardupilot", ("FENCE_ACTION", 4), ("FENCE_ALT_MAX", 25.0))])
@pytest.mark.parametrize("backend", BACKENDS)
def test_parameters_over_either_backend(sim_vehicle, link_factory, backend, persona, int_param, float_param):
    """PARAMS on both transports (pymavlink: PARAM_SET in the dialect's encoding; MAVSDK: its Param
    plugin): ints and floats round trip, and the strategy's onboard limits are set as mission.app.live sets them."""
    sim = sim_vehicle(count=1, persona=persona, speedup=SPEEDUP)
    link = link_factory(backend, f"udpin:127.0.0.1:{sim.send_port(0)}")
    strategy = link.wait_heartbeat(5)
    assert PARAMS in link.capabilities
    for name, value in (int_param, float_param):
        assert link.get_param(name) != pytest.approx(value)
        assert link.set_param(name, value) == pytest.approx(value)
        assert link.get_param(name) == pytest.approx(value)
    for name, value in strategy.fence_params(40.0, 150.0, "land").items():
        assert link.set_param(name, value) == pytest.approx(value)
    # no vehicle answers a parameter it does not have: every attempt (param_retries + 1 = 8 over
    # pymavlink) waits out its timeout, so keep each short
    with pytest.raises(CommandError, match="vehicle 1: PARAM_REQUEST_READ NO_SUCH_PARAM failed"):
        link.get_param("NO_SUCH_PARAM", timeout_s=0.2)


def test_client_to_listen_port_with_udpout(sim_vehicle, link_factory):
    """pymavlink udpout to the vehicle's listen port gets telemetry back (PX4 SITL behaviour)."""
    sim = sim_vehicle(count=1, persona="px4", speedup=SPEEDUP)
    link = link_factory("pymavlink", f"udpout:127.0.0.1:{sim.listen_port(0)}")
    link.wait_heartbeat(5)
    link.request_streams(20)
    link.wait_until(lambda t: math.isfinite(t.pos_ned[0]), 5, "a local position")


def test_several_vehicles_on_one_port_by_sysid(sim_vehicle):
    """Three vehicles (three processes) all send to one port; one connection serves them all."""
    from simproc import free_base_port
    shared = free_base_port(1)
    sims = [sim_vehicle(count=1, persona="px4", speedup=SPEEDUP,
                        extra=["--instance", k, "--target-port", shared - k, "--spawn", f"{2 * k},0,0"])
            for k in range(3)]
    assert len(sims) == 3
    with MavConnection(f"udpin:127.0.0.1:{shared}", LinkConfig()) as conn:
        assert conn.discover(3, 10) == [1, 2, 3]
        links = [conn.vehicle(s) for s in (1, 2, 3)]
        for link in links:
            link.wait_heartbeat(5)
            link.request_streams(20)
        # a command reaches only its vehicle: arm vehicle 2 alone
        links[1].arm()
        tels = [lk.wait_until(lambda t: math.isfinite(t.pos_ned[0]), 5, "position") for lk in links]
        assert [t.armed for t in tels] == [False, True, False]
        assert all(lk.stats.received > 10 and lk.stats.bad == 0 for lk in links)
        links[1].disarm()


def test_signing_key_lets_us_command_and_locks_out_unsigned(sim_vehicle, link_factory):
    key = bytes(range(32))
    sim = sim_vehicle(count=1, persona="px4", speedup=SPEEDUP, extra=["--signing-key", key.hex()])
    cfg = LinkConfig(signing_key=key, command_timeout_s=0.3, command_retries=1)
    with MavConnection(f"udpin:127.0.0.1:{sim.send_port(0)}", cfg) as conn:
        link = conn.vehicle(1)
        link.wait_heartbeat(5)
        # arm() resends param_retries times (7 by default, with back-off: 16 s of silence), not command_retries
        with MavConnection(f"udpout:127.0.0.1:{sim.listen_port(0)}",
                           LinkConfig(command_timeout_s=0.3, command_retries=1, param_retries=1)) as rogue_conn:
            rogue = rogue_conn.vehicle(1)   # unsigned: the vehicle never takes it as a peer
            with pytest.raises(CommandError, match="vehicle 1: MAV_CMD_COMPONENT_ARM_DISARM failed: TIMEOUT"):
                rogue.arm()
            assert rogue.stats.received == 0
            assert not link.telemetry().armed
        link.set_mode("AUTO.LOITER")    # the key holder can
        assert link.telemetry().mode == "AUTO.LOITER"
        assert link.stats.command_failures == 0

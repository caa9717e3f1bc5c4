"""A vehicle's links in process over real loopback sockets: the API link and the persona's GCS link
(PX4: UDP to the GCS port, ArduPilot: a TCP listener), each with its own stream table.

The server is stepped by hand, so rates are counted on the vehicle clock (what was received while
a known span of sim time was simulated), whatever else loads the machine."""
import select
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav
from simproc import free_base_port, free_port

from sim_vehicle.endpoint import TcpLink
from sim_vehicle.server import SimConfig, SimServer
from sim_vehicle.streams import ONBOARD_RATES_HZ, PX4_NORMAL_RATES_HZ

STEPS_PER_S = 250


class Client:
    """A pymavlink ground station that counts what it receives per message type."""

    def __init__(self, url: str, sysid: int = 255):
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=190, dialect="common",
                                               autoreconnect=False)
        self.counts: dict[str, int] = {}
        self.got: list = []

    def drain(self) -> None:
        while (m := self.conn.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                self.counts[m.get_type()] = self.counts.get(m.get_type(), 0) + 1
                self.got.append(m)

    def reset(self) -> None:
        self.drain()
        self.counts.clear()
        self.got.clear()

    def close(self) -> None:
        self.conn.close()


def _fly(server: SimServer, seconds: float, clients) -> None:
    """Simulate `seconds` of vehicle time, serving the links and draining the clients every 0.1 s."""
    for _ in range(round(seconds * 10)):
        for _ in range(STEPS_PER_S // 10):
            server.step(1, streams=True)
            server.poll(0.0)
        time.sleep(0.001)      # loopback delivery
        for c in clients:
            c.drain()


def _rates(counts: dict[str, int], seconds: float) -> dict[str, float]:
    return {k: v / seconds for k, v in counts.items()}


def _assert_rates(counts, expected_hz, seconds, link):
    for name, hz in expected_hz.items():
        got = counts.get(name, 0)
        assert abs(got - hz * seconds) <= 1.5, f"{link} {name}: {got} in {seconds} s, expected {hz} Hz; {counts}"


@pytest.fixture
def px4(request):
    base = free_base_port(1)
    gcs_port = free_port()
    config = SimConfig(persona="px4", base_port=base, gcs_link=True, gcs_local_base=free_port(), gcs_port=gcs_port,
                       gcs_rates_hz=getattr(request, "param", ()))
    api = Client(f"udpin:127.0.0.1:{base}")
    gcs = Client(f"udpin:127.0.0.1:{gcs_port}")
    server = SimServer(config)
    try:
        yield server, api, gcs
    finally:
        server.close()
        api.close()
        gcs.close()


def test_px4_gcs_link_streams_the_normal_set_beside_the_api_links_onboard_set(px4):
    server, api, gcs = px4
    _fly(server, 1.0, (api, gcs))
    assert gcs.got and gcs.got[0].get_srcSystem() == 1
    api.reset(), gcs.reset()
    _fly(server, 10.0, (api, gcs))
    _assert_rates(gcs.counts, PX4_NORMAL_RATES_HZ, 10.0, "GCS link")
    _assert_rates(api.counts, ONBOARD_RATES_HZ, 10.0, "API link")
    print("GCS link Hz", _rates(gcs.counts, 10.0), "API link Hz", _rates(api.counts, 10.0))


@pytest.mark.parametrize("px4", [(("LOCAL_POSITION_NED", 50.0), ("ATTITUDE", 50.0))], indirect=True)
def test_gcs_rate_raises_gcs_streams_as_px4_sitls_startup_script_does(px4):
    server, api, gcs = px4
    _fly(server, 1.0, (api, gcs))
    api.reset(), gcs.reset()
    _fly(server, 4.0, (api, gcs))
    _assert_rates(gcs.counts, dict(PX4_NORMAL_RATES_HZ, LOCAL_POSITION_NED=50.0, ATTITUDE=50.0), 4.0, "GCS link")
    _assert_rates(api.counts, ONBOARD_RATES_HZ, 4.0, "API link")


def test_set_message_interval_changes_only_the_link_it_came_in_on(px4):
    server, api, gcs = px4
    _fly(server, 1.0, (api, gcs))      # the udpin clients learn where the vehicle sends from
    gcs.conn.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 500_000,
                                   0, 0, 0, 0, 0)
    api.conn.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_GPS_RAW_INT, -1,
                                   0, 0, 0, 0, 0)
    api.reset(), gcs.reset()
    _fly(server, 10.0, (api, gcs))
    acks = {name: [m.command for m in c.got if m.get_type() == "COMMAND_ACK"] for name, c in (("api", api), ("gcs", gcs))}
    assert acks == {"api": [mav.MAV_CMD_SET_MESSAGE_INTERVAL], "gcs": [mav.MAV_CMD_SET_MESSAGE_INTERVAL]}
    assert abs(gcs.counts.get("ATTITUDE", 0) - 20) <= 1.5, gcs.counts           # 2 Hz asked on the GCS link
    assert abs(api.counts.get("ATTITUDE", 0) - 500) <= 1.5, api.counts          # the API link keeps 50 Hz
    assert api.counts.get("GPS_RAW_INT", 0) == 0
    assert abs(gcs.counts.get("GPS_RAW_INT", 0) - 10 * PX4_NORMAL_RATES_HZ["GPS_RAW_INT"]) <= 1.5


def test_replies_go_to_the_requesting_link_and_statustext_to_every_link(px4):
    server, api, gcs = px4
    _fly(server, 1.0, (api, gcs))
    gcs.conn.mav.param_request_read_send(1, 1, b"MPC_XY_VEL_MAX", -1)
    gcs.conn.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)   # refused: not armed
    api.reset(), gcs.reset()
    _fly(server, 0.5, (api, gcs))
    assert "PARAM_VALUE" in gcs.counts and "PARAM_VALUE" not in api.counts
    assert "COMMAND_ACK" in gcs.counts and "COMMAND_ACK" not in api.counts
    texts = [[m.text for m in c.got if m.get_type() == "STATUSTEXT"] for c in (api, gcs)]
    assert texts[0] == texts[1] == ["Land denied: not armed"]


@pytest.fixture
def ardupilot():
    base = free_base_port(1)
    tcp = free_port(socket.SOCK_STREAM)
    server = SimServer(SimConfig(persona="ardupilot", base_port=base, gcs_link=True, tcp_base=tcp))
    api = Client(f"udpin:127.0.0.1:{base}")
    try:
        yield server, api, tcp
    finally:
        server.close()
        api.close()


def test_ardupilot_tcp_link_sends_heartbeats_until_asked_then_its_own_streams(ardupilot):
    server, api, port = ardupilot
    _fly(server, 1.0, (api,))                 # nobody on TCP: the API link streams as before
    tcp = Client(f"tcp:127.0.0.1:{port}")
    try:
        _fly(server, 5.0, (api, tcp))
        assert set(tcp.counts) == {"HEARTBEAT"} and 4 <= tcp.counts["HEARTBEAT"] <= 6, tcp.counts
        tcp.conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 5, 1)
        api.reset(), tcp.reset()
        _fly(server, 10.0, (api, tcp))
        _assert_rates(tcp.counts, {"HEARTBEAT": 1.0, "GLOBAL_POSITION_INT": 5.0, "LOCAL_POSITION_NED": 5.0}, 10.0, "TCP")
        assert "ATTITUDE" not in tcp.counts
        _assert_rates(api.counts, ONBOARD_RATES_HZ, 10.0, "API link")   # the UDP link's rates did not change
    finally:
        tcp.close()
    _fly(server, 0.5, (api,))
    link = server.gcs_links[0]
    assert not link.connected and server.autopilot.streams[1].earliest == float("inf")   # nothing sent for it
    # the next client starts afresh from the defaults (HEARTBEAT only)
    again = Client(f"tcp:127.0.0.1:{port}")
    try:
        _fly(server, 3.0, (again,))
        assert set(again.counts) == {"HEARTBEAT"}, again.counts
    finally:
        again.close()


def _frame(msg, seq=0) -> bytes:
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    enc.seq = seq
    return msg.pack(enc)


def test_tcp_link_completes_frames_split_across_reads_and_counts_garbage():
    link = TcpLink(1, ("127.0.0.1", 0))
    client = socket.create_connection(link.listener.getsockname())
    try:
        deadline = time.monotonic() + 5
        while not link.connected and time.monotonic() < deadline:
            link.receive()          # accepts the client
        hb = _frame(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        cmd = _frame(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 1)
        bad = bytearray(hb)
        bad[-1] ^= 0xFF             # bad CRC

        def feed(chunk: bytes) -> list:
            client.sendall(chunk)
            select.select([link.client], [], [], 1.0)    # small loopback writes arrive whole
            return link.receive()

        got = feed(hb[:1]) + feed(hb[1:7])
        assert got == []                                        # a frame in parts is not a message yet
        got = feed(hb[7:] + cmd[:5])
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        got = feed(cmd[5:] + b"\x00garbage" + bytes(bad) + hb)
        assert [m.get_type() for m in got] == ["COMMAND_LONG", "HEARTBEAT"]
        assert got[0].command == mav.MAV_CMD_COMPONENT_ARM_DISARM
        assert link.counters.rx_bad >= 2 and link.counters.rx_ok == 3
        client.close()
        deadline = time.monotonic() + 5
        while link.connected and time.monotonic() < deadline:
            link.receive()
        assert not link.connected      # the client's end closes the link; the listener stays
    finally:
        client.close()
        link.close()


def test_a_taken_gcs_port_costs_that_vehicle_its_gcs_link_with_a_warning_not_the_flight():
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    base = free_base_port(2)
    port = taken.getsockname()[1]
    try:
        server = SimServer(SimConfig(count=2, persona="ardupilot", base_port=base, gcs_link=True, tcp_base=port - 10))
        try:
            assert len(server.warnings) == 1 and "vehicle 1: no GCS link" in server.warnings[0]
            assert f"127.0.0.1:{port}" in server.warnings[0]
            assert server.gcs_links[0] is not None and server.gcs_links[1] is None
            api = Client(f"udpin:127.0.0.1:{base + 1}")
            try:
                _fly(server, 1.0, (api,))
                assert api.counts.get("HEARTBEAT", 0) >= 1 and api.counts.get("LOCAL_POSITION_NED", 0) >= 25
            finally:
                api.close()
        finally:
            server.close()
    finally:
        taken.close()

"""`sim-vehicle`'s ground-station links over loopback, as QGroundControl and MAVProxy use them:
PX4's UDP GCS link (normal-mode streams unasked, beside the API link's onboard set) and
ArduPilot's TCP SERIAL0 (HEARTBEAT only until asked). Rates are counted on the vehicle clock."""
import math
import socket

import pytest
from pymavlink import mavutil
from simproc import MavClient, free_port

from sim_vehicle.streams import ONBOARD_RATES_HZ, PX4_NORMAL_RATES_HZ

pytestmark = pytest.mark.slow
M = mavutil.mavlink
GUIDED = 4
TIMED = ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")   # streams that carry time_boot_ms


class RateMeter:
    """Messages per vehicle second of the TIMED streams, from their own time_boot_ms."""

    def __init__(self, client: MavClient):
        self.client = client
        self.stamps: dict[str, list[float]] = {k: [] for k in TIMED}
        take = client._take

        def record(m):
            if m.get_type() in self.stamps:
                self.stamps[m.get_type()].append(m.time_boot_ms / 1000.0)
            take(m)
        client._take = record

    def rates(self, t0: float, t1: float) -> dict[str, float]:
        return {k: sum(t0 <= t < t1 for t in v) / (t1 - t0) for k, v in self.stamps.items()}


def _pump_both(a: MavClient, b: MavClient, until) -> None:
    a.wait(lambda: (b.pump(0.01), until())[1], "vehicle time")


def test_px4_gcs_link_is_heard_at_its_rates_beside_the_api_link(sim_vehicle):
    gcs_port = free_port()
    sim = sim_vehicle(persona="px4", speedup=2.0, gcs_link=True,
                      extra=("--gcs-local-port", free_port(), "--gcs-port", gcs_port))
    qgc = MavClient(f"udpin:127.0.0.1:{gcs_port}")          # QGroundControl's side: it only listens
    api = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    try:
        gcs_meter, api_meter = RateMeter(qgc), RateMeter(api)
        _pump_both(qgc, api, lambda: qgc.latest.get("HEARTBEAT") and api.latest.get("HEARTBEAT") and qgc.t > 1.0)
        assert qgc.latest["HEARTBEAT"].get_srcSystem() == sim.sysid(0)
        assert qgc.latest["HEARTBEAT"].autopilot == M.MAV_AUTOPILOT_PX4
        t0 = qgc.t
        _pump_both(qgc, api, lambda: qgc.t > t0 + 6.0 and api.t > t0 + 6.0)
        got_gcs, got_api = gcs_meter.rates(t0, t0 + 6.0), api_meter.rates(t0, t0 + 6.0)
        for name in TIMED:
            assert got_gcs[name] == pytest.approx(PX4_NORMAL_RATES_HZ[name], rel=0.2, abs=0.4), (name, got_gcs)
            assert got_api[name] == pytest.approx(ONBOARD_RATES_HZ[name], rel=0.2), (name, got_api)
        hb = [t for t in qgc.heartbeat_times if t0 <= t]
        assert len(hb) >= 5, hb
    finally:
        qgc.close()
        api.close()


def test_mavproxy_style_tcp_client_flies_the_ardupilot_persona(sim_vehicle):
    port = free_port(socket.SOCK_STREAM)
    sim = sim_vehicle(persona="ardupilot", speedup=4.0, gcs_link=True, extra=("--tcp-port", port))
    assert any(f"GCS link tcp 127.0.0.1:{port}" in line for line in sim.output), sim.output
    gcs = MavClient(f"tcp:127.0.0.1:{port}")                # mavproxy.py --master tcp:127.0.0.1:PORT
    try:
        gcs.wait(lambda: len(gcs.heartbeat_times) >= 2, "two heartbeats over TCP")
        assert set(gcs.latest) == {"HEARTBEAT"}, set(gcs.latest)   # nothing else until asked
        gcs.mav.request_data_stream_send(sim.sysid(0), 1, M.MAV_DATA_STREAM_ALL, 10, 1)
        gcs.wait(lambda: {"LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS"} <= gcs.latest.keys(), "telemetry over TCP")
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, expect=M.MAV_RESULT_ACCEPTED)
        gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(gcs.armed, "armed in the heartbeat over TCP")
        gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 3.0, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: abs(gcs.pos()[2] + 3.0) < 0.2, "takeoff to 3 m seen over TCP")
    finally:
        gcs.close()


def test_a_taken_gcs_port_is_a_warning_and_the_vehicle_flies(sim_vehicle):
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    try:
        sim = sim_vehicle(persona="px4", speedup=2.0, gcs_link=True,
                          extra=("--gcs-local-port", port, "--gcs-port", free_port()))
        warning = [line for line in sim.output if line.startswith("sim-vehicle: warning:")]
        assert warning and f"vehicle 0: no GCS link: cannot listen on 127.0.0.1:{port}" in warning[0], sim.output
        api = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
        try:
            api.wait(lambda: api.latest.get("LOCAL_POSITION_NED") and api.t > 1.0, "the API link's telemetry")
            api.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        finally:
            api.close()
        assert sim.process.poll() is None
    finally:
        taken.close()

"""sim_vehicle/endpoint.py: a vehicle's signed MAVLink link over loopback UDP."""
import os
import socket
import time
import types

from pymavlink.dialects.v20 import common as mav

from sim_vehicle import endpoint as ep_module
from sim_vehicle.endpoint import Endpoint

EPOCH = 1420070400     # MAVLink signing timestamps: 10 us units since 2015-01-01


def test_signed_vehicle_running_for_minutes_is_accepted_by_a_ground_station_joining_now(monkeypatch):
    """A vehicle started 5 minutes ago has sent frames since; a ground station with the key that
    starts now (its timestamp = the clock) takes a new stream only if it is under a minute old."""
    key = os.urandom(32)
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    gcs_sock.settimeout(5.0)
    started = time.time() - 300.0
    monkeypatch.setattr(ep_module, "time", types.SimpleNamespace(time=lambda: started))
    vehicle = Endpoint(7, ("127.0.0.1", 0), gcs_sock.getsockname(), signing_key=key)
    try:
        for _ in range(1000):     # 1000 frames in 5 minutes: pymavlink alone adds 10 ms to the timestamp
            vehicle.send(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        gcs_sock.settimeout(0.5)
        try:
            while gcs_sock.recv(512):
                pass
        except socket.timeout:
            pass
        gcs_sock.settimeout(5.0)
        monkeypatch.setattr(ep_module, "time", time)      # now
        vehicle.send(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        frame = gcs_sock.recv(512)
    finally:
        vehicle.close()
        gcs_sock.close()
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs.signing.secret_key = key
    gcs.signing.timestamp = int((time.time() - EPOCH) * 1e5)
    msgs = gcs.parse_buffer(frame)
    assert msgs and msgs[0].get_type() == "HEARTBEAT", [getattr(m, "reason", m) for m in msgs or []]
    assert msgs[0].get_srcSystem() == 7

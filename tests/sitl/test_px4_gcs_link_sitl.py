"""Real PX4 SITL's GCS link, measured the way tests/integration/test_gcs_links.py measures
sim-vehicle's: what PX4 sends to 14550 unasked, per vehicle second, against the PX4 persona's
normal-mode set (sim_vehicle.streams.PX4_NORMAL_RATES_HZ).

PX4 SITL's startup script (px4-rc.mavlink) raises four of them to 50 Hz on that link; the
persona keeps the mode's rates unless told (`sim-vehicle --gcs-rate`). Of those four only
LOCAL_POSITION_NED is checked: ATTITUDE, ATTITUDE_QUATERNION and GLOBAL_POSITION_INT did not come
at all in the first 30 vehicle seconds of an instance (measured), though the script asks for them."""
import collections
import socket
import time

import pytest
import sitlproc
from pymavlink import mavutil

from sim_vehicle.streams import PX4_NORMAL_RATES_HZ

pytestmark = pytest.mark.sitl
INSTANCE = 9                   # sysid 10; its GCS link sends from 18579
GCS_PORT = 14550
SPAN_S = 8.0                   # vehicle seconds counted
RAISED_TO_50_HZ = ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION")
SETTLE_S = 20.0                # from this vehicle time on: EKF2 publishes attitude and position by then
WALL_TIMEOUT_S = 120.0


def test_px4_sitl_gcs_link_streams_the_normal_set_unasked():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(("127.0.0.1", GCS_PORT))
    except OSError:
        pytest.skip(f"UDP {GCS_PORT} is taken (a ground station runs here)")
    finally:
        probe.close()
    fleet = sitlproc.start("px4", 1, first=INSTANCE)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", dialect="common", source_system=254)
    try:
        sysid = INSTANCE + 1
        seen: list[tuple[str, float]] = []      # (type, vehicle time) of sysid's messages, in order
        clock = None
        end = time.monotonic() + WALL_TIMEOUT_S
        while time.monotonic() < end and (clock is None or clock < SETTLE_S + SPAN_S + 1.0):
            m = gcs.recv_match(blocking=True, timeout=0.5)
            if m is None or m.get_srcSystem() != sysid or m.get_type() == "BAD_DATA":
                continue    # other PX4 instances on this machine send to 14550 too
            if hasattr(m, "time_boot_ms"):
                clock = max(clock or 0.0, m.time_boot_ms / 1000.0)
            if clock is not None:
                seen.append((m.get_type(), clock))
        assert seen and clock >= SETTLE_S + SPAN_S, f"PX4 instance {INSTANCE} not heard on {GCS_PORT}"
        t0 = SETTLE_S
        counts = collections.Counter(kind for kind, t in seen if t0 <= t < t0 + SPAN_S)
        rates = {k: counts[k] / SPAN_S for k in PX4_NORMAL_RATES_HZ}
        print("PX4 SITL GCS link Hz:", {k: round(v / SPAN_S, 2) for k, v in sorted(counts.items())})
        for name, hz in PX4_NORMAL_RATES_HZ.items():
            if name not in RAISED_TO_50_HZ:
                assert rates[name] == pytest.approx(hz, rel=0.3, abs=0.3), (name, rates)
        assert rates["LOCAL_POSITION_NED"] == pytest.approx(50.0, rel=0.2), rates
    finally:
        gcs.close()
        fleet.stop()

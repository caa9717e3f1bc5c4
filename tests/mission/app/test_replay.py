import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bridge.tlog import TlogWriter
from mission.app.replay import FlightMeta, origins_from_global, read_telemetry, trajectory_from_tlog

HOME = (47.397742, 8.545594, 488.0)


def _encoder(sysid):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.robust_parsing = True
    return mav


def _write_flight(path, n_samples=100, rate=50.0):
    """Two vehicles flying east at 1 m/s in their own local frames, vehicle 2 booted 7 s later."""
    encoders = {1: _encoder(1), 2: _encoder(2)}
    boot_offset = {1: 10.0, 2: 3.0}
    with TlogWriter(path) as w:
        for k in range(n_samples):
            t = k / rate
            for sysid, mav in encoders.items():
                tb = round((boot_offset[sysid] + t) * 1000)
                # NED: east is y; altitude 5 m up is z = -5
                w.write(mav.local_position_ned_encode(tb, 0.0, t * 1.0, -5.0, 0.0, 1.0, 0.0).pack(mav), 1e9 + t)
                w.write(mav.attitude_encode(tb, 0.1, 0.0, 0.0, 0, 0, 0).pack(mav), 1e9 + t)
    return boot_offset


def test_common_frame_sampling_and_tilt(tmp_path):
    path = tmp_path / "flight.tlog"
    boot = _write_flight(path)
    meta = FlightMeta(config="x.yaml", overrides={}, sysids=[1, 2],
                      origins_enu=[[0.0, 0.0, 0.0], [4.0, -2.0, 0.0]], t0_boot_s=[boot[1], boot[2]],
                      rate_hz=10.0, offsets=[[0, 0, 0], [4, -2, 0]], t_end_s=1.5)
    traj = trajectory_from_tlog(path, meta)
    assert traj.t.shape == (16,)
    # at mission time 1.0 s each vehicle is 1 m east of its own origin, 5 m up
    k = 10
    np.testing.assert_allclose(traj.pos[k, 0], [1.0, 0.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(traj.pos[k, 1], [5.0, -2.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(traj.vel[k, 1], [1.0, 0.0, 0.0], atol=1e-6)
    assert traj.tilt[k, 0] == pytest.approx(0.1, abs=1e-6)
    assert traj.active.all()


def test_a_re_anchored_clock_is_sampled_where_the_flight_sampled_it(tmp_path):
    """Vehicle 2's clock map skipped 0.4 s at mission t = 0.5 (it ran ahead): from then on the
    replay samples it 0.4 s further on its own clock, as the live fleet did."""
    path = tmp_path / "flight.tlog"
    boot = _write_flight(path)
    meta = FlightMeta(config="x.yaml", overrides={}, sysids=[1, 2], origins_enu=[[0, 0, 0], [0, 0, 0]],
                      t0_boot_s=[boot[1], boot[2]], rate_hz=10.0, offsets=[[0, 0, 0], [0, 0, 0]], t_end_s=1.5,
                      clock_steps=[[], [[0.5, 0.4]]])
    traj = trajectory_from_tlog(path, meta)
    np.testing.assert_allclose(traj.pos[:, 0, 0], traj.t, atol=1e-6)                     # untouched
    np.testing.assert_allclose(traj.pos[:, 1, 0], traj.t + np.where(traj.t >= 0.5 - 1e-9, 0.4, 0.0), atol=1e-6)


def test_truncated_log_replays_up_to_last_complete_message(tmp_path):
    path = tmp_path / "flight.tlog"
    boot = _write_flight(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 + 7])  # cut in the middle of a record
    meta = FlightMeta(config="x.yaml", overrides={}, sysids=[1, 2], origins_enu=[[0, 0, 0], [0, 0, 0]],
                      t0_boot_s=[boot[1], boot[2]], rate_hz=50.0, offsets=[[0, 0, 0], [0, 0, 0]], t_end_s=None)
    traj = trajectory_from_tlog(path, meta)
    # half the records: about 1 s of the 2 s flight survives, every surviving sample is exact
    assert 0.9 <= traj.t[-1] <= 1.0
    np.testing.assert_allclose(traj.pos[:, 0, 0], traj.t, atol=1e-6)


def test_origins_from_global_position(tmp_path):
    from contracts.frames import enu_to_ned, ned_offset_to_geodetic
    path = tmp_path / "g.tlog"
    mav = _encoder(3)
    origin_enu = np.array([12.0, -7.0, 0.0])
    local_ned = np.array([1.0, 2.0, -3.0])
    lat, lon, alt = ned_offset_to_geodetic(*HOME, enu_to_ned(origin_enu) + local_ned)
    with TlogWriter(path) as w:
        w.write(mav.local_position_ned_encode(1000, *local_ned, 0, 0, 0).pack(mav))
        w.write(mav.global_position_int_encode(1000, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                               3000, 0, 0, 0, 0).pack(mav))
    origins = origins_from_global(read_telemetry(path, [3]), HOME)
    np.testing.assert_allclose(origins[0], origin_enu, atol=0.02)  # 1e-7 deg quantisation ~ 1 cm


def test_samples_off_the_tick_are_interpolated_reordered_and_gaps_held(tmp_path):
    """A vehicle sampling 10 ms off the coordinator's ticks at 5 m/s is placed where it was at the
    tick (not 5 cm behind); samples delivered out of order by a jittery link are sorted; across a
    gap longer than STALE_S the last position is held, not bridged."""
    path = tmp_path / "flight.tlog"
    mav = _encoder(1)
    times = [k / 50.0 + 0.010 for k in range(100) if not 60 <= k < 130]  # 20 ms period, 10 ms phase
    times += [3.0 + k / 50.0 + 0.010 for k in range(20)]                 # back after a 1.8 s outage
    records = [(t, mav.local_position_ned_encode(round(t * 1000), 0.0, 5.0 * t, -5.0, 0.0, 5.0, 0.0))
               for t in times]
    records[10], records[11] = records[11], records[10]
    with TlogWriter(path) as w:
        for t, msg in records:
            w.write(msg.pack(mav), 1e9 + t)
            w.write(mav.attitude_encode(round(t * 1000), 0.0, 0.0, 0.0, 0, 0, 0).pack(mav), 1e9 + t)
    meta = FlightMeta(config="x.yaml", overrides={}, sysids=[1], origins_enu=[[0, 0, 0]], t0_boot_s=[0.0],
                      rate_hz=50.0, offsets=[[0, 0, 0]], t_end_s=3.3)
    traj = trajectory_from_tlog(path, meta)
    flying = traj.t[(traj.t >= 0.02) & (traj.t <= 1.18)]
    east = traj.pos[(traj.t >= 0.02) & (traj.t <= 1.18), 0, 0]
    np.testing.assert_allclose(east, 5.0 * flying, atol=5e-3)   # whole-ms clock: <= 0.5 ms * 5 m/s
    last_before_gap = 5.0 * times[59]
    in_gap = (traj.t > times[59] + 0.05) & (traj.t < 3.0)
    np.testing.assert_allclose(traj.pos[in_gap, 0, 0], last_before_gap, atol=1e-3)
    assert not traj.active[(traj.t > times[59] + 1.1) & (traj.t < 3.0)].any()

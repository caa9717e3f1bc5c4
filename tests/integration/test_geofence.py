"""Geofence both ways (issue 5), real sim-vehicle processes over loopback UDP, sim speedup 4.

(a) the coordinator: it never sends a setpoint outside the fence; it clamps (margin 1 m), reports
    one "geofence_clamp" event per vehicle, and sets each vehicle's own fence (GF_*) from the
    scenario. Once through `formation run` with a YAML scenario whose path climbs above the fence
    (configs/fenced_triangle.yaml). A goal above the fence is refused before anything flies, by the
    loader (tests/mission/test_config.py) and by `formation fly` (tests/integration/test_fly_safety.py).
(b) the vehicle: a pymavlink ground station flies a vehicle with GF_MAX_VER_DIST set above the
    fence in OFFBOARD (or ArduPilot GUIDED with FENCE_*); it breaches, and holds or lands per
    GF_ACTION / FENCE_ACTION, saying so in a STATUSTEXT.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from simproc import MavClient, formation, free_base_port

from bridge.tlog import direction_of, read_tlog
from mission.app.replay import FlightMeta
from mission.config.load import load_scenario

pytestmark = pytest.mark.slow
M = mavutil.mavlink
REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 4.0


def _telemetry_altitudes(out: Path) -> dict[int, float]:
    """Max altitude (m above its own home) each vehicle reported, from the tlog."""
    top: dict[int, float] = {}
    for rec in read_tlog(out / "flight.tlog", types={"LOCAL_POSITION_NED"}):
        if direction_of(rec.msg) == "in":
            s = rec.msg.get_srcSystem()
            top[s] = max(top.get(s, -math.inf), -rec.msg.z)
    return top


def _sent_setpoints_enu(out: Path) -> np.ndarray:
    """Every SET_POSITION_TARGET_LOCAL_NED position we sent, in the common ENU frame."""
    meta = FlightMeta.load(out / "flight.json")
    origins = {s: np.asarray(o) for s, o in zip(meta.sysids, meta.origins_enu)}
    rows = []
    for rec in read_tlog(out / "flight.tlog", types={"SET_POSITION_TARGET_LOCAL_NED"}):
        m = rec.msg
        if direction_of(m) == "out" and not m.type_mask & 0b111 and m.target_system in origins:
            rows.append(origins[m.target_system] + np.array([m.y, m.x, -m.z]))
    return np.array(rows)


def _statustexts(out: Path) -> set[str]:
    return {r.msg.text for r in read_tlog(out / "flight.tlog", types={"STATUSTEXT"})}


def test_formation_run_clamps_a_path_that_climbs_above_the_fence(tmp_path):
    cfg = REPO / "configs" / "fenced_triangle.yaml"
    scenario = load_scenario(cfg)
    ceiling = scenario.geofence.max_altitude_m
    # the coordinator's clamp on exact vehicles (simproc.IDEAL, as formation() starts them)
    res = formation("run", cfg, "--speedup", SPEEDUP, "--base-port", free_base_port(3), "--out", tmp_path, timeout=150)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["reached"]
    clamps = [e for e in r["events"] if e["event"] == "geofence_clamp"]
    assert sorted(e["vehicle"] for e in clamps) == [0, 1, 2]          # once per vehicle
    fences = {e["sysid"]: e["detail"] for e in r["events"] if e["event"] == "geofence"}
    assert set(fences) == {1, 2, 3} and all(f"GF_MAX_VER_DIST={ceiling:g}" in d for d in fences.values())
    sent = _sent_setpoints_enu(tmp_path)
    # a whole mission's stream, none above the ceiling: ~3700 setpoints at 50 Hz of vehicle time,
    # down to 987 measured when a loaded machine made the coordinator catch up in longer steps
    assert len(sent) > 300 and sent[:, 2].max() <= ceiling
    top = _telemetry_altitudes(tmp_path)
    assert max(top.values()) <= ceiling, top
    assert not any("Geofence" in t for t in _statustexts(tmp_path))      # the vehicles' fence never had to act
    print(f"fenced_triangle: ceiling {ceiling} m, highest setpoint {sent[:, 2].max():.3f} m, "
          f"highest vehicle {max(top.values()):.3f} m, settle {r['settle_time_s']} s")


def _param(gcs: MavClient, name: str, value: float, ptype=M.MAV_PARAM_TYPE_REAL32):
    gcs.mav.param_set_send(1, 1, name.encode(), value, ptype)
    gcs.wait(lambda: (p := gcs.latest.get("PARAM_VALUE")) is not None and p.param_id == name
             and abs(p.param_value - value) < 1e-3, f"{name} = {value}")


def _px4_int(v: int) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<i", v))[0]


@pytest.mark.parametrize("action, mode_name, custom_mode", [
    (2, "AUTO.LOITER", (4 << 16) | (3 << 24)),       # GF_ACTION 2: hold
    (5, "AUTO.LAND", (4 << 16) | (6 << 24)),         # GF_ACTION 5: land
])
def test_px4_vehicle_breaching_its_fence_holds_or_lands(sim_vehicle, action, mode_name, custom_mode):
    sim = sim_vehicle(persona="px4", speedup=SPEEDUP)
    gcs = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    fence_alt = 6.0
    try:
        gcs.wait(lambda: gcs.latest.get("LOCAL_POSITION_NED"), "telemetry")
        _param(gcs, "GF_MAX_VER_DIST", fence_alt)
        gcs.mav.param_set_send(1, 1, b"GF_ACTION", _px4_int(action), M.MAV_PARAM_TYPE_INT32)
        gcs.wait_sim(0.3)
        hover = (0.0, 0.0, -3.0)
        for _ in range(10):
            gcs.set_target(3576, pos=hover)
            gcs.wait_sim(0.05)
        gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: (gcs.set_target(3576, pos=hover), abs(gcs.pos()[2] - hover[2]) < 0.3)[-1],
                 "OFFBOARD hover at 3 m", wall_timeout=30)
        # now command it far above the fence and keep streaming that
        above = (0.0, 0.0, -15.0)
        top = 0.0
        gcs.wait(lambda: (gcs.set_target(3576, pos=above),
                          gcs.latest["HEARTBEAT"].custom_mode == custom_mode)[-1],
                 f"{mode_name} after the breach", wall_timeout=30)
        t_end = gcs.t + 4.0
        late = []                                  # altitudes in the last second
        while gcs.t < t_end:                       # the setpoints above the fence continue, ignored
            gcs.set_target(3576, pos=above)
            gcs.pump(0.02)
            top = max(top, -gcs.pos()[2])
            if gcs.t > t_end - 1.0:
                late.append(-gcs.pos()[2])
        assert any(t.startswith("Geofence breached") and mode_name in t for t in gcs.texts), gcs.texts
        st = gcs.latest["SYS_STATUS"]
        assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE or action == 5
        assert top < fence_alt + 1.5, f"climbed to {top:.2f} m with the fence at {fence_alt} m"
        if action == 2:
            # holds where it breached (after braking): steady, just above the fence
            assert max(late) - min(late) < 0.15 and abs(gcs.vel()[2]) < 0.2, f"not holding: {late[::10]}"
            assert fence_alt - 0.2 < late[-1] < fence_alt + 1.0
        else:
            gcs.wait(lambda: not gcs.armed(), "landed and disarmed", wall_timeout=40)
            assert -gcs.pos()[2] < 0.3
        print(f"GF_ACTION {action}: fence {fence_alt} m, highest {top:.2f} m, then {mode_name}")
    finally:
        gcs.close()


def test_ardupilot_vehicle_breaching_its_fence_brakes(sim_vehicle):
    sim = sim_vehicle(persona="ardupilot", speedup=SPEEDUP)
    gcs = MavClient(f"udpin:127.0.0.1:{sim.base_port}")
    guided, brake = 4, 17
    try:
        gcs.wait(lambda: gcs.latest.get("HEARTBEAT") and gcs.latest.get("LOCAL_POSITION_NED"), "telemetry")
        for name, value in (("FENCE_ACTION", 4.0), ("FENCE_ALT_MAX", 10.0), ("FENCE_ENABLE", 1.0)):
            _param(gcs, name, value)
        gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, guided, expect=M.MAV_RESULT_ACCEPTED)
        gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_ACCEPTED)
        gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 4.0, expect=M.MAV_RESULT_ACCEPTED)
        gcs.wait(lambda: -gcs.pos()[2] > 3.8, "takeoff to 4 m")
        gcs.set_target(3576, pos=(0.0, 0.0, -20.0))
        gcs.wait(lambda: gcs.latest["HEARTBEAT"].custom_mode == brake, "BRAKE after the breach", wall_timeout=30)
        top, t_end = 0.0, gcs.t + 3.0
        while gcs.t < t_end:
            gcs.set_target(3576, pos=(0.0, 0.0, -20.0))    # refused outside GUIDED
            gcs.pump(0.02)
            top = max(top, -gcs.pos()[2])
        assert any(t.startswith("Geofence breached") and "BRAKE" in t for t in gcs.texts), gcs.texts
        assert top < 11.5 and abs(gcs.vel()[2]) < 0.2
    finally:
        gcs.close()

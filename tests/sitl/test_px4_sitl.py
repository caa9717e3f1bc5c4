"""`formation fly` against real PX4 SITL (SIH) x3 at speed factor 3, one fleet for the module (see conftest.py)."""
import time

import pytest

import sitlproc
from flights import FORMATION_KEPT_M, armed_after, assert_flown, fly, hold_config, kill_mid_mission
from simproc import formation

pytestmark = pytest.mark.sitl


@pytest.fixture(scope="module")
def px4_3():
    fleet = sitlproc.start("px4", 3, speedup=3.0)
    yield fleet
    fleet.stop()


@pytest.fixture(scope="module")
def px4_triangle(px4_3, tmp_path_factory):
    """The triangle flown once for the module: its report checked, its tlog replayed."""
    out = tmp_path_factory.mktemp("px4") / "px4"
    return fly(px4_3, out), out


# ---------------------------------------------------------------- PX4 SITL, speed factor 3
def test_px4_triangle_speedup_3(px4_triangle):
    proc, out = px4_triangle
    assert_flown(proc, out, settle_s=22.0, formation_error_m=0.15, tilt_rad=0.35)


def test_px4_replay_of_the_real_tlog_reproduces_its_report(px4_triangle, tmp_path):
    proc, out = px4_triangle
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    rep = formation("replay", out / "flight.tlog", "--out", tmp_path / "replay", timeout=300)
    assert rep.returncode == 0, rep.stderr[-2000:]
    live, again = sitlproc.report(out), sitlproc.report(tmp_path / "replay")
    for key in ("settle_time_s", "formation_error_max_m", "formation_error_mean_m", "min_separation_m",
                "max_tilt_rad", "max_speed_mps"):
        # settle_time_s is None (and must stay None) for a flight that did not reach
        assert (again[key] is None) == (live[key] is None), key
        if live[key] is not None:
            assert again[key] == pytest.approx(live[key], rel=0.01, abs=1e-6), key
    assert again["reached"] == live["reached"]


def test_px4_mavsdk_backend_flies_the_triangle(px4_3, tmp_path):
    proc = fly(px4_3, tmp_path / "mavsdk", backend="mavsdk")
    assert_flown(proc, tmp_path / "mavsdk", settle_s=22.0, formation_error_m=0.15, tilt_rad=0.35)


def test_px4_lost_coordinator_lands_by_default_and_holds_for_resume(px4_3, tmp_path):
    kill_mid_mission(px4_3, tmp_path / "killed")
    assert armed_after(px4_3, 90.0) == {4 + k + 1: False for k in range(3)}
    # with `hold` the formation waits in the air for a restarted coordinator
    cfg = hold_config(tmp_path)
    kill_mid_mission(px4_3, tmp_path / "killed-hold", config=cfg)
    time.sleep(3.0)   # past COM_OF_LOSS_T: every vehicle failed safe into its hold
    proc = fly(px4_3, tmp_path / "resumed", "--resume", config=cfg)
    assert proc.returncode in (0, 3), proc.stderr[-3000:]     # taken over (5 = refused), flown, landed
    r = sitlproc.report(tmp_path / "resumed")
    assert r["resumed"] and r["landing_error"] is None
    assert r["formation_error_max_m"] <= FORMATION_KEPT_M

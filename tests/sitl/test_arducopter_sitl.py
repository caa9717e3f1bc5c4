"""`formation fly` against real ArduCopter SITL x3 at speedup 3, one fleet for the module (see conftest.py)."""
import pytest

import sitlproc
from flights import armed_after, assert_flown, fly, kill_mid_mission

pytestmark = pytest.mark.sitl


@pytest.fixture(scope="module")
def arducopter3():
    fleet = sitlproc.start("arducopter", 3, speedup=3.0)
    yield fleet
    fleet.stop()


# ---------------------------------------------------------------- ArduCopter SITL, speedup 3
def test_arducopter_far_origin_exits_2_with_nothing_armed(arducopter3, tmp_path):
    # ArduCopter's field is at -35.36, 149.17; PX4's Zurich home as the origin is 16,500 km off
    proc = fly(arducopter3, tmp_path / "far", "--origin", "47.397742,8.545594,488", timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "from the origin" in proc.stderr and "nothing" in proc.stderr, proc.stderr[-2000:]
    assert armed_after(arducopter3, 10.0) == {1: False, 2: False, 3: False}


def test_arducopter_triangle_speedup_3_origin_from_the_vehicles(arducopter3, tmp_path):
    proc = fly(arducopter3, tmp_path / "ap3")
    assert "origin" in proc.stderr and "HOME_POSITION" in proc.stderr, proc.stderr[-2000:]
    assert_flown(proc, tmp_path / "ap3", settle_s=22.0, formation_error_m=0.10, tilt_rad=0.35, speed_mps=5.5)


def test_arducopter_lost_coordinator_lands_every_vehicle(arducopter3, tmp_path):
    kill_mid_mission(arducopter3, tmp_path / "killed")
    # FS_GCS_TIMEOUT (5 s of vehicle time), then LAND from a few metres, at speedup 3
    assert armed_after(arducopter3, 90.0) == {1: False, 2: False, 3: False}

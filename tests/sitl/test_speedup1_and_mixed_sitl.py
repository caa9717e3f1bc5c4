"""`formation fly` on real SITL at speedup 1 (ArduCopter, PX4), and a mixed PX4 + ArduCopter fleet."""
import pytest

import sitlproc
from flights import assert_flown, fly

pytestmark = pytest.mark.sitl


# ---------------------------------------------------------------- speedup 1 and a mixed fleet
@pytest.mark.parametrize("kind", ["arducopter", "px4"])
def test_triangle_at_speedup_1(kind, tmp_path):
    fleet = sitlproc.start(kind, 3, speedup=1.0, first=7 if kind == "px4" else 44)
    try:
        proc = fly(fleet, tmp_path / kind)
    finally:
        fleet.stop()
    if kind == "arducopter":
        assert_flown(proc, tmp_path / kind, settle_s=22.0, formation_error_m=0.10, tilt_rad=0.35, speed_mps=5.5)
    else:
        assert_flown(proc, tmp_path / kind, settle_s=22.0, formation_error_m=0.15, tilt_rad=0.35)


def test_mixed_fleet_two_px4_one_arducopter(tmp_path):
    px4 = sitlproc.start("px4", 2, speedup=3.0, first=7)
    east = sitlproc.PX4_HOME[1] + 2 * sitlproc.PX4_EAST_DEG     # next in the PX4 row, 5.5 m east
    ap = sitlproc.start("arducopter", 1, speedup=3.0, first=48,
                        homes=[(sitlproc.PX4_HOME[0], east, sitlproc.PX4_HOME[2], 0.0)])
    try:
        mixed = sitlproc.SitlFleet("mixed", 3, 3.0, px4.endpoints + ap.endpoints, px4.run_dir)
        proc = fly(mixed, tmp_path / "mixed")
    finally:
        px4.stop()
        ap.stop()
    assert_flown(proc, tmp_path / "mixed", settle_s=25.0, formation_error_m=0.3, tilt_rad=0.35)

"""`formation fly` of a mixed fleet: two real PX4 SITL and one ArduCopter SITL at speedup 3, in one row."""
import pytest

import sitlproc
from flights import assert_flown, fly

pytestmark = pytest.mark.sitl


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

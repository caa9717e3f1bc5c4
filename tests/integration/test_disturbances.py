"""Wind gusts and GPS noise from the simulator, `formation run` over loopback UDP (speedup 4).

sim-vehicle adds seeded gusts to the air the vehicles fly in (physics) and white noise to the
positions they report (telemetry only: the vehicles' own control is unaffected, as with a noisy
GNSS receiver feeding the ground station). The coordinator keeps flying the formation: no
vehicle is judged unhealthy or dropped, the goal is reached, nobody comes closer than the
minimum separation. That its reference does not chase the noise (it sees the measured positions
only through the leash's 1 m deadband) is shown exactly in-process: tests/mission/test_failsafe.py.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from bridge.tlog import direction_of, read_tlog
from simproc import free_base_port

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
GUST_STD, GPS_NOISE = 1.5, 0.1   # m/s, m (std); white noise 0.3 m keeps the measured goal distance above the 0.5 m tolerance


def test_gusts_and_gps_noise_are_flown_through(tmp_path):
    scene = yaml.safe_load((REPO / "configs" / "triangle.yaml").read_text())
    scene["sim"] = {"gust_std": GUST_STD, "gps_noise": GPS_NOISE}
    config = tmp_path / "triangle_disturbed.yaml"
    config.write_text(yaml.safe_dump(scene))
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "mission.cli", "run", str(config), "--speedup", "4",
                          "--base-port", str(free_base_port(3)), "--out", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads((out / "report.json").read_text())
    assert r["reached"] and not [e for e in r["events"] if e["event"] in ("dropped", "unhealthy", "failsafe")]
    assert r["min_separation_m"] >= 1.0 and r["min_clearance_m"] >= 0.5
    # the telemetry really was noisy: position minus the integral of the (noise-free) velocity
    meta = json.loads((out / "flight.json").read_text())
    rows = [(m.time_boot_ms * 1e-3, m.x, m.vx) for rec in read_tlog(out / "flight.tlog", types={"LOCAL_POSITION_NED"})
            if direction_of(m := rec.msg) == "in" and m.get_srcSystem() == 1]
    t, x, vx = np.asarray(sorted(rows)).T
    jitter = np.diff(x) - 0.5 * (vx[1:] + vx[:-1]) * np.diff(t)
    assert np.std(jitter) == pytest.approx(GPS_NOISE * np.sqrt(2), rel=0.2)
    # ... and the formation error measured on it is the noise's, not the flight's (clean ~0.01 m)
    assert r["formation_error_max_m"] <= 4 * GPS_NOISE
    print(f"gusts {GUST_STD} m/s + GPS noise {GPS_NOISE} m: formation error {r['formation_error_max_m']:.3f} m "
          f"max, {r['formation_error_mean_m']:.3f} m mean (measured, noise included), settle {r['settle_time_s']} s")

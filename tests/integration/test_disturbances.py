"""Wind gusts and GPS noise from the simulator, `formation run` over loopback UDP (speedup 4).

sim-vehicle adds seeded gusts to the air the vehicles fly in (physics) and white noise to the
positions they report (telemetry only: the vehicles' own control is unaffected, as with a noisy
GNSS receiver feeding the ground station). Over UDP: the scenario's sim.gust_std / sim.gps_noise
reach the vehicles (the noise is measured in the tlog), and the coordinator keeps flying the
formation on that telemetry: no vehicle is judged unhealthy or dropped, nobody comes closer than
the minimum separation or the obstacle's clearance, all land.

The mission is cut at 12 s (past the climb out and into the avoidance manoeuvre): that the goal
is still reached under the same gusts and noise, and that the formation error measured on noisy
positions is the noise's, not the flight's, is asserted in-process on the same physics, where
load cannot move it (tests/mission/app/test_failsafe.py::test_gusts_and_gps_noise_flown_in_process;
over UDP on a loaded machine the ground station's catch-up steps add their own error: 0.64 m
measured). That the reference does not chase the noise: test_failsafe.py too.
"""
import json

import numpy as np
import pytest
import yaml

from bridge.tlog import direction_of, read_tlog
from simproc import REPO, formation, free_base_port

pytestmark = pytest.mark.slow

GUST_STD, GPS_NOISE = 1.5, 0.1   # m/s, m (std); white noise 0.3 m keeps the measured goal distance above the 0.5 m tolerance
DURATION_S = 12.0


def test_gusts_and_gps_noise_are_flown_through(tmp_path):
    scene = yaml.safe_load((REPO / "configs" / "triangle.yaml").read_text())
    scene["sim"] = {"gust_std": GUST_STD, "gps_noise": GPS_NOISE}
    config = tmp_path / "triangle_disturbed.yaml"
    config.write_text(yaml.safe_dump(scene))
    out = tmp_path / "out"
    res = formation("run", config, "--speedup", 4, "--base-port", free_base_port(3), "--duration", DURATION_S,
                    "--out", out, timeout=240)
    assert res.returncode == 3, res.stderr[-3000:]      # 3: cut short of the goal, landed and disarmed
    r = json.loads((out / "report.json").read_text())
    assert r["landing_error"] is None and r["duration_s"] >= DURATION_S - 0.1
    assert not [e for e in r["events"] if e["event"] in ("dropped", "unhealthy", "failsafe")], r["events"]
    assert r["min_separation_m"] >= 1.0 and r["min_clearance_m"] >= 0.5
    kinds = {(e["sysid"], e["event"]) for e in r["events"]}
    assert all({(s, "armed"), (s, "disarmed")} <= kinds for s in (1, 2, 3)), kinds
    # the telemetry really was noisy: position minus the integral of the (noise-free) velocity
    rows = [(m.time_boot_ms * 1e-3, m.x, m.vx) for rec in read_tlog(out / "flight.tlog", types={"LOCAL_POSITION_NED"})
            if direction_of(m := rec.msg) == "in" and m.get_srcSystem() == 1]
    t, x, vx = np.asarray(sorted(rows)).T
    jitter = np.diff(x) - 0.5 * (vx[1:] + vx[:-1]) * np.diff(t)
    assert np.std(jitter) == pytest.approx(GPS_NOISE * np.sqrt(2), rel=0.2)
    # the flight went on: the vehicles climbed out towards the goal (30, 30, 30)
    traj = np.load(out / "trajectory.npz")
    assert np.all(traj["pos"][-1, :, 2] > 10.0), traj["pos"][-1]
    print(f"gusts {GUST_STD} m/s + GPS noise {GPS_NOISE} m: formation error {r['formation_error_max_m']:.3f} m "
          f"max, {r['formation_error_mean_m']:.3f} m mean (measured, noise included)")

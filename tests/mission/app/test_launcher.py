"""`formation run`'s simulator launcher: GCS ports that move with the base port, warnings passed on."""
import subprocess
import sys

import numpy as np

from mission.app.launcher import _StderrWatch, gcs_link_args


def test_gcs_ports_are_the_sitl_layout_at_the_default_base_and_move_with_it():
    assert gcs_link_args(14540, "px4", 3) == ["--gcs-local-port", "18570"]
    assert gcs_link_args(14540, "ardupilot", 3) == ["--tcp-port", "5760"]
    # tests fly on free bases 100 apart: their GCS ports are as far apart
    assert gcs_link_args(24000, "px4", 3) == ["--gcs-local-port", "28030"]
    assert gcs_link_args(24100, "ardupilot", 3) == ["--tcp-port", "15320"]
    # shifted out of 1..65535: no GCS link rather than no flight
    assert gcs_link_args(2000, "ardupilot", 3) == ["--no-gcs-link"]
    assert gcs_link_args(62000, "px4", 3) == ["--no-gcs-link"]


def test_a_simulators_warning_reaches_the_user_while_it_runs(capsys):
    code = ("import sys; print('sim-vehicle: warning: vehicle 0: no GCS link: taken', file=sys.stderr, flush=True);"
            "print('other noise', file=sys.stderr)")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
    watch = _StderrWatch(proc)
    proc.wait(timeout=30)
    assert watch.last_line() == "other noise"
    proc.stderr.close()
    err = capsys.readouterr().err
    assert err == "formation: sim-vehicle: warning: vehicle 0: no GCS link: taken\n"


def test_a_gust_field_and_an_airframe_spread_reach_the_simulators_as_they_reach_fast():
    """sim.gust_length and sim.airframe_spread go to every sim-vehicle process (into its SimConfig;
    the field read in the spawn points' frame), and `--fast` flies the same airframes."""
    from fastflights import scenario
    from mission.app.inproc import InProcessFleet
    from mission.app.launcher import SimVehicles
    from sim_vehicle.cli import config_from_args

    from sim_vehicle.server import SimServer

    sc = scenario("triangle", **{"sim.gust_std": 1.5, "sim.gust_length": 20.0, "sim.airframe_spread": 0.1})
    (cmd,) = SimVehicles(sc, speedup=1.0).commands()
    config = config_from_args(cmd[3:])      # after python -m sim_vehicle
    assert (config.gust_std, config.gust_length, config.airframe_spread) == (1.5, 20.0, 0.1)
    fast = InProcessFleet(sc).quads
    assert (fast.wind.gust_std_mps, fast.wind.gust_length_m) == (1.5, 20.0)
    sim = SimServer(config, send=lambda i, m: None).fleet
    np.testing.assert_array_equal(sim.mass_kg, fast.mass_kg)
    np.testing.assert_array_equal(sim.max_thrust_n, fast.max_thrust_n)
    assert len(set(fast.mass_kg)) == 3

"""`formation`'s exit status from a flight report (mission/app/cli.py EXIT_CODES); its run options."""
from pathlib import Path

import pytest

from mission.app.cli import _exit_code, main


@pytest.mark.parametrize("reached, landing_error, code", [
    (True, None, 0),
    (False, None, 3),
    (True, "vehicle 2: disarmed not reached within 60 s", 4),
    # a vehicle left in the air is reported even when the mission also fell short
    (False, "vehicle 2: disarmed not reached within 60 s", 4),
])
def test_exit_code_puts_a_landing_failure_first(reached, landing_error, code):
    assert _exit_code({"reached": reached, "landing_error": landing_error}) == code


TRIANGLE = str(Path(__file__).resolve().parents[3] / "configs" / "triangle.yaml")


def test_sim_params_reach_every_sim_vehicle_command(monkeypatch):
    import mission.app.live as live
    seen = []

    class Stop(Exception):
        pass

    class Capture(live.SimVehicles):
        def start(self):
            seen.extend(self.commands())
            raise Stop
    monkeypatch.setattr(live, "SimVehicles", Capture)
    with pytest.raises(Stop):
        main(["run", TRIANGLE, "--no-plots", "--sim-param", "MPC_LAND_SPEED=1", "--sim-param", "COM_DISARM_LAND=1"])
    assert seen and all(cmd[-4:] == ["--param", "MPC_LAND_SPEED=1", "--param", "COM_DISARM_LAND=1"] for cmd in seen)


def test_sim_params_are_refused_with_fast(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", TRIANGLE, "--fast", "--sim-param", "MPC_LAND_SPEED=1"])
    assert exc.value.code == 2 and "--sim-param" in capsys.readouterr().err

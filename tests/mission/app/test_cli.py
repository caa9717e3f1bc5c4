"""`formation`'s exit status from a flight report (mission/app/cli.py EXIT_CODES)."""
import pytest

from mission.app.cli import _exit_code


@pytest.mark.parametrize("reached, landing_error, code", [
    (True, None, 0),
    (False, None, 3),
    (True, "vehicle 2: disarmed not reached within 60 s", 4),
    # a vehicle left in the air is reported even when the mission also fell short
    (False, "vehicle 2: disarmed not reached within 60 s", 4),
])
def test_exit_code_puts_a_landing_failure_first(reached, landing_error, code):
    assert _exit_code({"reached": reached, "landing_error": landing_error}) == code

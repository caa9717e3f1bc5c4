"""LinkFleet.take_over (`formation fly --resume`) on fake links: which vehicles it takes, and that a
refusal lands exactly the airborne vehicles it may command (no network; tests/integration/
test_resume.py flies it over UDP)."""
from types import SimpleNamespace

import numpy as np
import pytest

from bridge.autopilots.ardupilot import ArduCopterStrategy
from bridge.autopilots.px4 import PX4Strategy
from bridge.fleet import LinkFleet, TakeOverRefused
from bridge.errors import CommandError, LinkTimeout


class FakeLink:
    def __init__(self, sysid, strategy, mode, armed=True, landed="IN_AIR", z=10.0, switch_fails=False):
        self.sysid, self.name, self.strategy = sysid, f"vehicle {sysid}", strategy
        self.mode, self.armed, self.landed, self.z = mode, armed, landed, z
        self.switch_fails = switch_fails
        self.calls, self.events = [], []

    def telemetry(self):
        return SimpleNamespace(mode=self.mode, armed=self.armed, landed_state=self.landed,
                               pos_enu=np.array([0.0, 0.0, self.z]))

    def wait_until(self, pred, timeout_s, what):
        if not pred(self.telemetry()):
            raise LinkTimeout(f"{self.name}: {what}")

    def add_listener(self, cv):
        pass

    def note(self, name, detail=""):
        self.events.append(name)

    def hold_here(self):
        self.calls.append("hold_here")

    def start_offboard(self, timeout_s=10.0):
        self.calls.append("start_offboard")
        if self.switch_fails:
            raise CommandError(self.sysid, "MAV_CMD_DO_SET_MODE", "DENIED")
        self.mode = self.strategy.offboard_mode

    def land(self):
        self.calls.append("land")
        self.mode = self.strategy.land_mode

    def arm(self, timeout_s=5.0):
        raise AssertionError("take_over must never arm")


PX4, AP = PX4Strategy(), ArduCopterStrategy()


def test_takes_over_hovering_px4_and_ardupilot_vehicles_without_arming():
    links = [FakeLink(1, PX4, "AUTO.LOITER"), FakeLink(2, PX4, "OFFBOARD"),
             FakeLink(3, AP, "BRAKE"), FakeLink(4, AP, "GUIDED", landed="UNDEFINED", z=3.0)]
    LinkFleet(links).take_over()
    for link in links:
        assert link.calls == ["hold_here", "start_offboard"]   # the hold streams before the switch
        assert link.mode == link.strategy.offboard_mode and "take_over" in link.events


@pytest.mark.parametrize("odd, why", [
    (dict(mode="AUTO.RTL"), "in AUTO.RTL"),
    (dict(mode="POSCTL"), "in POSCTL"),
    (dict(armed=False, landed="ON_GROUND", z=0.0), "disarmed"),
    (dict(landed="ON_GROUND", z=0.6), "armed on the ground"),          # the land detector wins over z
    (dict(landed="UNDEFINED", z=0.3), "armed on the ground"),          # no landed state: z decides
])
def test_refuses_and_lands_only_the_vehicles_it_may_command(odd, why):
    links = [FakeLink(1, PX4, "AUTO.LOITER"), FakeLink(2, PX4, **{"mode": "AUTO.LOITER", **odd}),
             FakeLink(3, PX4, "AUTO.LOITER")]
    with pytest.raises(TakeOverRefused) as e:
        LinkFleet(links).take_over()
    assert f"vehicle 2: {why}" in str(e.value) and e.value.landed == [1, 3] and e.value.landing_error is None
    assert [lk.calls for lk in links] == [["land"], [], ["land"]]       # none switched, the odd one left alone


def test_a_failed_switch_lands_every_vehicle_it_took():
    links = [FakeLink(1, AP, "BRAKE"), FakeLink(2, AP, "LOITER", switch_fails=True)]
    with pytest.raises(TakeOverRefused) as e:
        LinkFleet(links).take_over()
    assert "DENIED" in str(e.value) and e.value.landed == [1, 2]
    assert all(lk.calls[-1] == "land" and lk.mode == "LAND" for lk in links)

"""LinkFleet.send on fake links (no network): what each vehicle is sent, in its own frame."""
import numpy as np

from bridge.autopilots.ardupilot import ArduCopterStrategy
from bridge.autopilots.px4 import PX4Strategy
from bridge.fleet import LinkFleet
from contracts.fleet import FleetSetpoint


class RecordingLink:
    def __init__(self, sysid, strategy):
        self.sysid, self.name, self.strategy = sysid, f"vehicle {sysid}", strategy
        self.sent = []

    def add_listener(self, cv):
        pass

    def close(self):
        pass

    def clock_now(self):
        return float("nan")   # no clock yet: no latency lead, the setpoint as given

    def send_setpoint(self, pos_enu, vel_enu=None, acc_enu=None):
        self.sent.append((np.array(pos_enu), vel_enu, acc_enu))


def test_the_drag_an_autopilot_leaves_is_fed_forward_in_the_acceleration():
    """PX4 SIH (1 m/s^2 per m/s uncompensated): a = a_ref + c v; a PX4 whose drag is not published:
    a_ref; ArduCopter takes no acceleration feed-forward at all. Positions go out in each
    vehicle's own frame (common ENU minus its origin)."""
    links = [RecordingLink(1, PX4Strategy()), RecordingLink(2, PX4Strategy()), RecordingLink(3, ArduCopterStrategy())]
    fleet = LinkFleet(links, spawn_enu=np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [8.0, 0.0, 0.0]]))
    fleet.drag_per_s[0] = 1.0
    vel = np.tile([2.0, -1.0, 0.5], (3, 1))
    acc = np.tile([0.5, 0.0, 0.0], (3, 1))
    fleet.send(FleetSetpoint(pos=np.array([[1.0, 2.0, 3.0]] * 3), vel=vel, acc=acc))
    (p0, v0, a0), = links[0].sent
    np.testing.assert_allclose(a0, [2.5, -1.0, 0.5])
    np.testing.assert_allclose(v0, vel[0])
    np.testing.assert_allclose(p0, [1.0, 2.0, 3.0])
    (p1, _, a1), = links[1].sent
    np.testing.assert_allclose(a1, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(p1, [-3.0, 2.0, 3.0])
    (_, v2, a2), = links[2].sent
    assert a2 is None and v2 is not None
    fleet.close()

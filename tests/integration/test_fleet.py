"""LinkFleet against real sim-vehicle processes: frame alignment, vehicle clocks, a short flight,
the tlog of the session. Both link backends, both personas."""
import numpy as np
import pytest

from bridge.fleet import FleetError, LinkFleet, open_links
from bridge.linkcore import LinkConfig
from bridge.tlog import TlogWriter, direction_of, read_tlog
from contracts.fleet import FleetSetpoint

BACKENDS = ["pymavlink", "mavsdk"]
HOME = (47.397742, 8.545594, 488.0)
SPEEDUP = 5.0


def endpoints(sim):
    return [f"udpin:127.0.0.1:{sim.send_port(i)}" for i in range(sim.count)]


def spawn_args(spawns):
    # "--opt=value": a value starting with "-" would read as an option
    return [f"--home={','.join(map(str, HOME))}"] + [f"--spawn={','.join(map(str, s))}" for s in spawns]


@pytest.mark.parametrize("backend", BACKENDS)
def test_alignment_from_global_position_matches_spawn_layout(sim_vehicle, backend):
    spawns = np.array([[0.0, 0.0, 0.0], [6.0, -3.0, 0.0], [-4.5, 7.25, 0.0]])
    sim = sim_vehicle(count=3, persona="px4", speedup=SPEEDUP, extra=spawn_args(spawns))
    links = open_links(endpoints(sim), 3, backend=backend, timeout_s=15)
    with LinkFleet(links, home_lla=HOME) as fleet:
        assert fleet.sysids == [1, 2, 3]
        fleet.wait_ready(timeout_s=15)
        origins = fleet.align()
        assert np.allclose(origins, spawns, atol=0.1)
        state = fleet.state()
        assert np.allclose(state.pos, spawns, atol=0.1)
        assert state.healthy.all() and state.t == 0.0
        # the reference taken from vehicle 0's HOME_POSITION instead of a configured home
        fleet.home_lla = None
        rel = fleet.align() - fleet.align()[0]
        assert np.allclose(rel, spawns - spawns[0], atol=0.1)


def test_unknown_backend_and_bad_spawn_are_clear_errors():
    with pytest.raises(ValueError, match="link backend must be 'pymavlink' or 'mavsdk', got 'grpc'"):
        open_links(["udpin:127.0.0.1:1"], 1, backend="grpc")
    with pytest.raises(ValueError, match="one endpoint per vehicle"):
        open_links(["udpin:127.0.0.1:1"], 2, backend="mavsdk")


@pytest.mark.slow   # a two-vehicle flight (engage, 8 s of mission, landing) per backend x persona
@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_fleet_flight_clock_and_tlog(sim_vehicle, tmp_path, backend, persona):
    spawns = np.array([[0.0, 0.0, 0.0], [4.0, 1.0, 0.0]])
    sim = sim_vehicle(count=2, persona=persona, speedup=SPEEDUP, extra=spawn_args(spawns))
    tlog = TlogWriter(tmp_path / "flight.tlog")
    links = open_links(endpoints(sim), 2, backend=backend, tlog=tlog, timeout_s=15,
                       cfg=LinkConfig(stream_rate_hz=50))
    with LinkFleet(links, spawn_enu=spawns) as fleet:
        fleet.wait_ready(timeout_s=15)
        assert np.allclose(fleet.align(), spawns)
        fleet.engage(takeoff_alt_m=1.0, timeout_s=30)
        fleet.start_clock()
        start = fleet.state()
        assert start.healthy.all()
        assert np.allclose(start.pos[:, :2], spawns[:, :2], atol=0.1)
        # the reference climbs to 2.5 m and slides 1 m north over 5 s, then holds
        goal = spawns + [0.0, 1.0, 2.5]
        period = 0.05
        t = 0.0
        state = start
        while t < 8.0:
            frac = np.clip(t / 5.0, 0.0, 1.0)
            ref = start.pos + frac * (goal - start.pos)
            vel = (goal - start.pos) / 5.0 if frac < 1.0 else np.zeros((2, 3))
            fleet.send(FleetSetpoint(pos=ref, vel=vel, acc=np.zeros((2, 3))))
            state = fleet.advance_to(t + period)
            assert state.t >= t + period - 1e-9      # later only if we lag the vehicles
            t = state.t
            assert state.healthy.all()
        assert np.allclose(state.pos, goal, atol=0.25), state.pos
        # state is sampled at mission time t on every vehicle's own clock (re-anchored if it ran ahead)
        for i, link in enumerate(fleet.links):
            at = float(fleet.clocks[i].clock(t))
            p, _, _, clock = link.sample_at(at)
            assert clock <= at + 1e-6
            assert np.allclose(p + fleet.origins_enu[i], state.pos[i])
        # a NaN row leaves that vehicle alone
        sp = FleetSetpoint(pos=np.vstack([goal[0], [np.nan] * 3]), vel=np.zeros((2, 3)), acc=np.zeros((2, 3)))
        before = [lk.stats.setpoints for lk in fleet.links]
        fleet.send(sp)
        assert [lk.stats.setpoints for lk in fleet.links] == [before[0] + 1, before[1]]

        fleet.land_all()
        fleet.wait_disarmed(timeout_s=45)
        events = fleet.events()
        for v in (0, 1):
            names = [e["event"] for e in events if e["vehicle"] == v]
            assert "armed" in names and "disarmed" in names and "mission_start" in names
        stats = fleet.link_stats()
        assert set(stats) == {"1", "2"}
        assert all(s["received"] > 100 and s["bad"] == 0 for s in stats.values())
    tlog.close()
    counts = {1: 0, 2: 0}
    outs = 0
    for rec in read_tlog(tmp_path / "flight.tlog", types={"LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"}):
        if direction_of(rec.msg) == "in":
            counts[rec.msg.get_srcSystem()] += 1
        else:
            outs += 1
    assert min(counts.values()) > 100 and outs > 100


def test_engage_failure_lists_each_vehicle(sim_vehicle):
    """Both vehicles refuse to arm (non-armable mode): one FleetError naming both."""
    sim = sim_vehicle(count=2, persona="px4", speedup=SPEEDUP)
    links = open_links(endpoints(sim), 2, timeout_s=15)
    with LinkFleet(links) as fleet:
        fleet.wait_ready(timeout_s=15)
        for link in links:
            link.set_mode("AUTO.LAND")
        with pytest.raises(FleetError, match=r"arm failed for 2 vehicle\(s\): vehicle 1: .*DENIED.*vehicle 2: .*DENIED"):
            fleet.arm_all()


class _ScriptedLink:
    """A link whose vehicle clock and positions the test sets by hand (no network)."""

    def __init__(self, sysid, origin_pos):
        import threading
        from bridge.stats import LinkStats, SampleRing
        self.sysid, self.name, self.events, self.stats = sysid, f"vehicle {sysid}", [], LinkStats()
        self.pos_clock_s, self.lost = float("nan"), False
        self.battery_fraction = float("nan")   # no battery reported
        self.sensors_failing = ()
        self.silence_s = 0.0
        self._pos, self._att = SampleRing(6), SampleRing(1)
        self._p = np.asarray(origin_pos, dtype=float)
        self._cvs = []
        self.sent = []
        self._lock = threading.Lock()

    def tick(self, clock, dz=0.0):
        with self._lock:
            self._pos.append(clock, (*(self._p + [0, 0, -dz]), 0, 0, 0))   # NED sample
            self._att.append(clock, (0.01,))
            self.pos_clock_s = clock
        for cv in self._cvs:
            with cv:
                cv.notify_all()

    def sample_at(self, clock_s):
        from bridge.stats import sample_from
        with self._lock:
            return sample_from(self._pos, self._att, clock_s)

    def add_listener(self, cv):
        self._cvs.append(cv)

    def telemetry(self):
        return type("T", (), {"pos_clock_s": self.pos_clock_s})()

    def clock_now(self):
        return self.pos_clock_s + self.silence_s   # the test says how long the vehicle has been silent

    clock_aligned_now = clock_now

    def wait_until(self, pred, timeout_s, what):
        return self.telemetry()

    def note(self, name, detail=""):
        self.events.append(type("E", (), {"t_wall": 0.0, "clock_s": self.pos_clock_s, "sysid": self.sysid,
                                          "name": name, "detail": detail})())

    def send_setpoint(self, pos_enu=None, vel_enu=None, acc_enu=None, yaw=None):
        self.sent.append((np.asarray(pos_enu), vel_enu, acc_enu))

    def reset_setpoint_gap(self):
        self.stats.max_setpoint_gap_s = 0.0

    def close(self):
        self.lost = True


def test_fleet_clock_lag_jump_and_stale_vehicle_without_network():
    import threading
    links = [_ScriptedLink(1, [0, 0, 0]), _ScriptedLink(2, [0, 0, 0])]
    for lk, boot in zip(links, (10.0, 250.0)):      # different boot clocks
        lk.tick(boot)
    fleet = LinkFleet(links, spawn_enu=np.array([[0.0, 0, 0], [3.0, 0, 0]]), stale_s=1.0, max_lag_s=0.25,
                      progress_timeout_s=5.0)
    fleet.start_clock()
    assert np.allclose(fleet.t0_boot_s, [10.0, 250.0])

    def run_vehicles(until, both=True):
        for k in range(1, int(until / 0.02) + 1):
            links[0].tick(10.0 + 0.02 * k, dz=0.1 * k)
            if both:
                links[1].tick(250.0 + 0.02 * k)

    feeder = threading.Thread(target=run_vehicles, args=(0.5,))
    feeder.start()
    state = fleet.advance_to(0.1)                   # waits for both clocks to reach mission t = 0.1
    feeder.join()
    assert state.t >= 0.1 and state.healthy.all()
    assert np.allclose(state.pos[1], [3.0, 0.0, 0.0])   # common frame = local + spawn origin
    # the vehicles are now at t = 0.5: asking for 0.12 is > max_lag_s behind -> latest common instant
    jumps = fleet.timing_stats()["lag_jumps"]      # the feeder may have outrun the first wait too
    state = fleet.advance_to(0.12)
    assert state.t == pytest.approx(0.5) and fleet.timing_stats()["lag_jumps"] == jumps + 1
    assert state.pos[0, 2] == pytest.approx(0.1 * 25)
    # vehicle 2 stops talking: after stale_s of the others' clock it is no longer waited for,
    # and once silent for stale_s of its own clock it is unhealthy
    links[1].silence_s = 1.5
    feeder = threading.Thread(target=lambda: [links[0].tick(10.5 + 0.02 * k) for k in range(1, 101)])
    feeder.start()
    state = fleet.advance_to(2.0)
    feeder.join()
    assert list(state.healthy) == [True, False]
    assert any(e["event"] == "unhealthy" and e["sysid"] == 2 for e in fleet.events())
    # NaN rows are not commanded; positions go out in each vehicle's local frame
    fleet.send(FleetSetpoint(pos=np.array([[1.0, 1, 1], [np.nan] * 3]), vel=np.zeros((2, 3)), acc=np.zeros((2, 3))))
    assert len(links[1].sent) == 0 and np.allclose(links[0].sent[-1][0], [1.0, 1, 1])
    with pytest.raises(ValueError, match=r"FleetSetpoint.pos must have shape \(2, 3\)"):
        fleet.send(FleetSetpoint(pos=np.zeros((3, 3)), vel=np.zeros((3, 3)), acc=np.zeros((3, 3))))
    fleet.close()
    assert all(lk.lost for lk in links)


def test_a_vehicle_whose_clock_runs_ahead_is_re_anchored_onto_its_latest_position():
    """Vehicle 2's clock runs at twice vehicle 1's (lockstep PX4 behind its speed factor beside an
    ArduCopter that is not): mission time follows vehicle 1, and vehicle 2 is sampled where it is
    now, not seconds in its past; the skips are kept so the replay maps its clock the same way."""
    links = [_ScriptedLink(1, [0, 0, 0]), _ScriptedLink(2, [0, 0, 0])]
    for lk in links:
        lk.tick(100.0)
    fleet = LinkFleet(links, spawn_enu=np.zeros((2, 3)), stale_s=5.0, max_lag_s=0.04, progress_timeout_s=5.0,
                      reanchor_clocks=True)
    fleet.start_clock()
    for k in range(1, 101):                         # 2 s of vehicle 1, 4 s of vehicle 2
        links[0].tick(100.0 + 0.02 * k)
        links[1].tick(100.0 + 0.04 * k, dz=0.04 * k)   # climbing 1 m/s on its own clock
        state = fleet.advance_to(0.02 * k)
    assert state.t == pytest.approx(2.0)
    # where vehicle 2 is now (4 m up), not at its clock 102 s (2 m): within the allowed lag
    assert state.pos[1, 2] == pytest.approx(4.0, abs=0.04 + 1e-9)
    skips = fleet.timing_stats()["clock_skips"]
    assert list(skips) == ["2"] and skips["2"]["offset_s"] == pytest.approx(2.0, abs=0.04 + 1e-9)
    clock = fleet.clocks[1]
    assert float(clock.mission(links[1].pos_clock_s)) == pytest.approx(2.0, abs=0.04 + 1e-9)
    assert fleet.clocks[0].steps == []
    ahead = [e for e in fleet.events() if e["event"] == "clock_ahead"]
    assert [e["sysid"] for e in ahead] == [2]       # said once, however often it is re-anchored
    fleet.close()

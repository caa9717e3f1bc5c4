"""N vehicle links as one `contracts.fleet.Fleet`, plus the start/stop sequences of a flight.

Frames: every vehicle reports LOCAL_POSITION_NED about its own origin (its EKF origin; for
sim-vehicle and PX4 multi-vehicle SITL its spawn point). ``origins_enu[i]`` is vehicle i's local
origin in the common ENU frame, taken either from the config's spawn offsets or from the
vehicle's GLOBAL_POSITION_INT paired with its LOCAL_POSITION_NED, relative to a reference
point (the configured home, else vehicle 0's HOME_POSITION). common = local_enu + origin.

Time: each vehicle has its own clock (time_boot_ms). ``start_clock()`` records every vehicle's
clock t0_i; mission time for vehicle i is clock_i - t0_i. ``advance_to(t)`` returns once every
healthy vehicle has reported a position with clock >= t0_i + t, and the state it returns samples
each vehicle at exactly that instant (latest sample at or before it, the tlog replay's rule).
No sleep stands in for vehicle time: it blocks on telemetry arriving. A caller slower than the
vehicles (they are already more than ``max_lag_s`` past t) gets their latest common instant
instead, so it steers on fresh data; ``timing_stats()`` counts those jumps. A vehicle whose clock
runs ahead of the others' (different rates: lockstep PX4 behind a requested speedup, ArduCopter
not) is, with ``reanchor_clocks``, re-anchored onto its latest instant: mission time for it is then
clock_i - t0_i - offset_i (``clocks[i]``, contracts.clockmap), kept for the replay. The lead is
judged on the latest arrivals, so a receive thread starved for longer than CLOCK_DRIFT_S passes for
a faster clock: off for the built-in vehicles (`formation run`), whose processes share one requested
speedup, where it cost formation coherence (0.44 m against 0.004-0.02 m over UDP at speedup 4).

Health: a vehicle is healthy while its heartbeat is not lost, it is still talking (silent for at
most ``stale_s`` of its own clock: simulators in several processes drift apart under speedup, so
"behind the others" means slow, not lost), its telemetry is finite, and it has not failed safe.
``advance_to`` waits for every vehicle that is still talking.

Failsafe (a vehicle leaving external control on its own): from ``start_clock()`` until
``land_all()``/``hold_all()``, a vehicle that was seen armed in its offboard mode (PX4 OFFBOARD,
ArduPilot GUIDED) and then reports another mode, or disarmed, without the coordinator asking, is
*released*, for good: typically the autopilot's setpoint-loss failsafe after a link outage (PX4:
COM_OF_LOSS_T without setpoints -> COM_OBL_RC_ACT, hold by default), or a pilot taking over. The
coordinator never switches a released vehicle back to OFFBOARD/GUIDED (the autopilot or the pilot
decided; a link that just came back is not trusted to fly a formation the vehicle already left):

- it gets no more setpoints and is reported unhealthy, so the mission loop stops following it and,
  LOST_AFTER_S later, drops it from the formation (a "dropped" event); the others fly on;
- if it is in the autopilot's hold mode (PX4 AUTO.LOITER, ArduPilot BRAKE: the failsafe hold,
  which on PX4 hovers until the battery runs out) the fleet commands it to LAND as soon as its
  telemetry is back; any other mode (LAND, RTL, a pilot's manual mode) is left alone;
- ``land_all()`` at the end of the mission skips it; a "failsafe" event records what happened.

With every vehicle released (a full outage longer than COM_OF_LOSS_T) the mission ends
SETTLE_HOLD_S later with nothing left to fly, and every vehicle lands. (mission.method.metrics counts a
formation whose vehicles were all dropped as within tolerance, so ``reached`` may read true.)
During the outage itself ``advance_to`` waits: mission time is the vehicles' clock.

Take-over (``take_over()``, `formation fly --resume`): a restarted coordinator may switch
vehicles a lost one left holding in the air back to OFFBOARD/GUIDED - the operator asked for it,
before any mission, which is why this is allowed while the automatic re-OFFBOARD above is not.
It is all or nothing: with any vehicle on the ground or in a mode not to take over from, no
formation is flown; the airborne vehicles it could have taken are landed instead.
"""
from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from bridge.errors import LinkError, LinkTimeout
from bridge.link import MavConnection
from bridge.linkapi import VehicleLinkApi
from bridge.linkcore import LinkConfig
from bridge.tlog import TlogWriter
from contracts.clockmap import ClockMap
from contracts.feedforward import carry
from contracts.fleet import FleetSetpoint, FleetState
from contracts.frames import geodetic_to_ned_offset, ned_to_enu


# Longest a setpoint is moved forward to meet the vehicle's clock (latency compensation): the
# coordinator's compute plus the link's delay; more is a stall, not latency.
MAX_LEAD_S = 0.25
# A vehicle whose lead on the fleet's mission time grew by this much (s) runs a faster clock: from
# then on it is re-anchored whenever it is ahead (see advance_to and contracts.clockmap)
CLOCK_DRIFT_S = 0.25
# take_over: above this over its local origin a vehicle without a landed state is in the air
AIRBORNE_M = 0.5


class FleetError(LinkError):
    """A fleet-wide step failed for some vehicles; the message lists each one's error."""

    def __init__(self, step: str, failures: dict[int, BaseException]):
        self.failures = failures
        lines = "; ".join(f"{e}" for e in failures.values())
        super().__init__(f"{step} failed for {len(failures)} vehicle(s): {lines}")


class TakeOverRefused(FleetError):
    """``take_over`` did not take every vehicle, so nothing is flown. ``landed``: system ids it
    commanded to LAND instead; ``landing_error``: why that failed, if it did (set by the caller
    too, when waiting for the touchdowns fails)."""

    def __init__(self, failures: dict[int, BaseException], landed: list[int], landing_error: str | None = None):
        super().__init__("take over", failures)
        self.landed, self.landing_error = landed, landing_error


def open_links(endpoints: Sequence[str], count: int, *, backend: str = "pymavlink",
               cfg: LinkConfig = LinkConfig(), tlog: TlogWriter | None = None,
               timeout_s: float = 30.0) -> list:
    """Connect to `count` vehicles behind the given endpoint URLs; links sorted by system id.

    pymavlink: every endpoint may carry several vehicles (told apart by system id).
    mavsdk: one vehicle per endpoint (MAVSDK's first autopilot on each).
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not endpoints:
        raise ValueError("at least one endpoint URL is needed")
    if backend == "mavsdk":
        from bridge.mavsdk_link import MavsdkLink
        if len(endpoints) != count:
            raise ValueError(f"the mavsdk backend needs one endpoint per vehicle: {count} vehicles, "
                             f"{len(endpoints)} endpoints")
        links = []
        try:
            for url in endpoints:
                links.append(MavsdkLink(url, cfg=cfg, tlog=tlog, timeout_s=timeout_s))
        except Exception:
            for link in links:
                link.close()
            raise
        return sorted(links, key=lambda lk: lk.sysid)
    if backend != "pymavlink":
        raise ValueError(f"link backend must be 'pymavlink' or 'mavsdk', got {backend!r}")
    conns = [MavConnection(url, cfg, tlog) for url in endpoints]
    deadline = time.monotonic() + timeout_s
    try:
        while sum(len(c.heard) for c in conns) < count:
            if time.monotonic() > deadline:
                heard = {c.url: sorted(c.heard) for c in conns}
                raise LinkTimeout(f"heard {sum(len(v) for v in heard.values())} of {count} vehicles "
                                  f"within {timeout_s:g} s: {heard}")
            with conns[0]._heard_cv:
                conns[0]._heard_cv.wait(0.05)
        links = []
        for c in conns:
            for sysid in sorted(c.heard):
                links.append(c.vehicle(sysid))
        dup = {lk.sysid for lk in links if sum(o.sysid == lk.sysid for o in links) > 1}
        if dup:
            raise LinkError(f"system id(s) {sorted(dup)} heard on more than one endpoint")
        links.sort(key=lambda lk: lk.sysid)
        for link in links:
            link.wait_heartbeat(max(1.0, deadline - time.monotonic()))  # raises for an unsupported autopilot
        return links[:count]
    except Exception:
        for c in conns:
            c.close()
        raise


class LinkFleet:
    """Fleet over vehicle links (see the module doc for frames, time and health)."""

    def __init__(self, links: Sequence[VehicleLinkApi], *, spawn_enu: np.ndarray | None = None,
                 home_lla: Sequence[float] | None = None, stale_s: float = 1.0,
                 progress_timeout_s: float = 10.0, use_acc: bool = True, max_lag_s: float = 0.25,
                 reanchor_clocks: bool = False):
        if not links:
            raise ValueError("LinkFleet needs at least one link")
        self.links = list(links)
        self.n = len(self.links)
        self.sysids = [lk.sysid for lk in self.links]
        if spawn_enu is not None:
            spawn_enu = np.asarray(spawn_enu, dtype=float)
            if spawn_enu.shape != (self.n, 3) or not np.all(np.isfinite(spawn_enu)):
                raise ValueError(f"spawn_enu must be a finite ({self.n}, 3) array, got shape {spawn_enu.shape}")
        if home_lla is not None and (len(home_lla) != 3 or not all(math.isfinite(v) for v in home_lla)):
            raise ValueError(f"home_lla must be (lat_deg, lon_deg, alt_m), got {home_lla!r}")
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s must be positive, got {stale_s!r}")
        self.spawn_enu = spawn_enu
        self.home_lla = tuple(home_lla) if home_lla is not None else None
        self.stale_s = stale_s
        self.progress_timeout_s = progress_timeout_s
        self.use_acc = use_acc
        self.max_lag_s = max_lag_s
        self.reanchor_clocks = reanchor_clocks   # see advance_to: for fleets whose clocks run at different rates
        self.lag_jumps = 0
        self.max_lag_seen_s = 0.0
        self.origins_enu = np.zeros((self.n, 3)) if spawn_enu is None else spawn_enu.copy()
        # (N,) 1/s: each vehicle's drag its autopilot leaves uncompensated, fed forward in send()
        # (AutopilotStrategy.uncompensated_drag_per_s; `fly` reads it with the onboard parameters)
        self.drag_per_s = np.zeros(self.n)
        self._reset_clocks(np.full(self.n, np.nan))
        self._t = 0.0
        self._lost_marked = np.zeros(self.n, dtype=bool)
        # failsafe watch (see the module doc): on between start_clock() and land_all()/hold_all()
        self._watch = False
        self._engaged = np.zeros(self.n, dtype=bool)    # seen armed in its offboard mode
        self.released = np.zeros(self.n, dtype=bool)    # left offboard on its own: not commanded again
        self._cv = threading.Condition()
        for link in self.links:
            link.add_listener(self._cv)
        # one worker per vehicle (up to 128): PX4 disarms a vehicle left armed on the ground too long
        self._pool = ThreadPoolExecutor(max_workers=min(128, self.n), thread_name_prefix="fleet")

    # ------------------------------------------------------------------ setup
    def each(self, step: str, fn, only: Sequence[int] | None = None) -> None:
        """Run fn(link) for every vehicle (or those in `only`) in parallel; FleetError listing every failure."""
        futures = {i: self._pool.submit(fn, self.links[i]) for i in (range(self.n) if only is None else only)}
        failures = {}
        for i, fut in futures.items():
            try:
                fut.result()
            except Exception as e:  # collected and reported together, naming each vehicle
                failures[self.sysids[i]] = e
        if failures:
            raise FleetError(step, failures)

    def wait_ready(self, timeout_s: float = 30.0, rate_hz: float | None = None, *, prearm: bool = True,
                   say=None, report_every_s: float = 10.0) -> None:
        """Wait as a ground station does until every vehicle can be flown: a HEARTBEAT (then its
        telemetry streams are requested), a position estimate (local and global), a home
        position and, with ``prearm``, the autopilot's own pre-arm checks passing (SYS_STATUS's
        PREARM_CHECK bit, when the vehicle reports it). Real autopilots take a while: ArduCopter
        SITL needs ~40 s for its EKF, PX4 ~30 s before its preflight checks settle.

        ``say(line)`` gets one line per vehicle whenever what it waits for changes, and again every
        ``report_every_s`` while it waits, with the vehicle's latest STATUSTEXT. LinkTimeout after
        timeout_s names every vehicle not ready and what it still waits for."""
        stages = [("a position estimate (LOCAL_POSITION_NED and GLOBAL_POSITION_INT)",
                   lambda t, s: s.is_ready(t) and bool(np.all(np.isfinite(t.global_lla)))),
                  ("a home position (HOME_POSITION)", lambda t, s: bool(np.all(np.isfinite(t.home_lla))))]
        if prearm:
            stages.append(("its pre-arm checks to pass", lambda t, s: not s.prearm_blocks(t)))
        start = time.monotonic()
        streams: dict[int, object] = {}
        leaving: dict[int, object] = {}
        waiting: dict[int, str | None] = {i: "" for i in range(self.n)}
        last_said = dict.fromkeys(range(self.n), -math.inf)

        def what_missing(i: int) -> str | None:
            link = self.links[i]
            strategy = getattr(link, "strategy", None)
            if strategy is None:
                if getattr(link, "strategy_error", None) is not None:
                    raise link.strategy_error
                return "a HEARTBEAT"
            if i not in streams:
                streams[i] = self._pool.submit(link.request_streams, rate_hz)
            if not streams[i].done():
                return "its telemetry streams (SET_MESSAGE_INTERVAL)"
            streams[i].result()   # a link error requesting them is raised here
            tel = link.telemetry()
            if prearm and (i in leaving or strategy.leave_offboard_before_arming(tel, link.streaming)):
                # as a ground station's user does: out of the offboard mode (left there disarmed
                # by the last flight) into the hold mode, whose pre-arm verdict is the real one
                if i not in leaving:
                    leaving[i] = self._pool.submit(link.hold)   # both transports (MAVSDK: its action plugin)
                if not leaving[i].done():
                    return (f"{strategy.hold_mode} (disarmed in {strategy.offboard_mode}, where it "
                            f"cannot pass its pre-arm checks without setpoints)")
                leaving.pop(i).result()   # a refused or unconfirmed mode change is raised here
                tel = link.telemetry()
            return next((what for what, ok in stages if not ok(tel, strategy)), None)

        while True:
            now = time.monotonic()
            for i in range(self.n):
                if waiting[i] is None:
                    continue
                missing = what_missing(i)
                if say is not None and (missing != waiting[i] or now - last_said[i] >= report_every_s):
                    link = self.links[i]
                    text = link.statustext.latest()
                    heard = f"; vehicle said: {text.text!r}" if text is not None else ""
                    kind = getattr(getattr(link, "strategy", None), "name", "autopilot unknown")
                    say(f"{link.name} ({kind}): " + (f"ready after {now - start:.0f} s" if missing is None else
                                                     f"waiting for {missing} ({now - start:.0f} s{heard})"))
                    last_said[i] = now
                waiting[i] = missing
            if all(w is None for w in waiting.values()):
                return
            if now - start > timeout_s:
                raise LinkTimeout(f"not ready within {timeout_s:g} s: " + "; ".join(
                    f"{self.links[i].name} waits for {w}{self.links[i].last_text()}"
                    for i, w in waiting.items() if w is not None))
            with self._cv:
                self._cv.wait(0.1)

    def align(self, timeout_s: float = 10.0) -> np.ndarray:
        """Compute origins_enu (spawn offsets if given, else from global positions); returns it."""
        if self.spawn_enu is not None:
            self.origins_enu = self.spawn_enu.copy()
            return self.origins_enu
        tels = [lk.wait_until(lambda t: np.all(np.isfinite(t.global_lla)) and np.all(np.isfinite(t.pos_ned)),
                              timeout_s, "a global and local position") for lk in self.links]
        ref = self.home_lla
        if ref is None:
            t0 = self.links[0].wait_until(lambda t: np.all(np.isfinite(t.home_lla)), timeout_s,
                                          "HOME_POSITION (the reference of the common frame)")
            ref = tuple(float(v) for v in t0.home_lla)
        self.origins_enu = np.array([origin_from_global(ref, t.global_lla, t.pos_ned) for t in tels])
        return self.origins_enu

    def engage(self, takeoff_alt_m: float = 1.0, timeout_s: float = 60.0, rounds: int = 3) -> None:
        """Every vehicle from the ground to following setpoints (PX4: armed in OFFBOARD on the
        ground; ArduPilot: GUIDED, armed, NAV_TAKEOFF to takeoff_alt_m).

        Returns when all of them are engaged *at once*: a vehicle that disarmed again while the
        others were still engaging (PX4 disarms after COM_DISARM_PRFLT, 10 s, armed on the ground
        without taking off: a slow lossy link, or a speedup making wall-clock retries long in
        vehicle time) or left its offboard mode is engaged again, up to ``rounds`` times."""
        todo = list(range(self.n))
        for _ in range(rounds):
            self.each("engage", lambda link: link.engage(takeoff_alt_m, timeout_s), only=todo)
            todo = [i for i, link in enumerate(self.links) if not self._external(link)]
            if not todo:
                return
            for i in todo:
                tel = self.links[i].telemetry()
                self.links[i].note("re-engage", f"{'armed' if tel.armed else 'disarmed'} in {tel.mode} "
                                   "after engaging, before the mission started")
        raise FleetError("engage", {self.sysids[i]: LinkError(f"{self.links[i].name}: not armed in its "
                                                              f"offboard mode after {rounds} attempts")
                                    for i in todo})

    def take_over(self, timeout_s: float = 30.0) -> None:
        """Every vehicle from a hold in the air back to following setpoints, without arming or
        taking off (see the module doc): each streams its current position (so the switch does
        not move it), then OFFBOARD (PX4) / GUIDED (ArduPilot).

        TakeOverRefused when a vehicle is disarmed, on the ground or in a mode outside its
        strategy's takeover_modes, or a switch fails: then the vehicles it may command (armed,
        airborne, in a takeover mode) are landed; the others are left to whoever has them."""
        def landed_state(link):   # EXTENDED_SYS_STATE comes at 2 Hz; ArduPilot may never send it
            with contextlib.suppress(LinkTimeout):
                link.wait_until(lambda t: t.landed_state != "UNDEFINED", 1.0, "a landed state")

        def grab(link):
            link.hold_here()
            link.start_offboard(timeout_s)
        self.each("landed state", landed_state)
        why = {i: self._why_not_taken(link) for i, link in enumerate(self.links)}
        ours = [i for i, w in why.items() if w is None]
        failures = {self.sysids[i]: LinkError(f"{self.links[i].name}: {w}") for i, w in why.items() if w}
        if not failures:
            for link in self.links:
                tel = link.telemetry()
                link.note("take_over", f"from {tel.mode} at z_enu {tel.pos_enu[2]:.1f} m")
            try:
                self.each("take over", grab)
                failures = {self.sysids[i]: LinkError(f"{link.name}: not armed in its offboard mode after "
                                                      "the switch") for i, link in enumerate(self.links)
                            if not self._external(link)}
            except FleetError as e:
                failures = e.failures
            if not failures:
                return
        landing_error = None
        try:
            self.each("land", lambda link: link.land(), only=ours)
        except FleetError as e:
            landing_error = str(e)
        raise TakeOverRefused(failures, landed=[self.sysids[i] for i in ours], landing_error=landing_error)

    @staticmethod
    def _why_not_taken(link) -> str | None:
        """None if take_over may take this vehicle, else why not."""
        strategy = getattr(link, "strategy", None)
        if strategy is None:
            return "autopilot unknown"
        tel = link.telemetry()
        # The land detector's word when there is one (a baro drifts by 0.5 m on the ground);
        # without EXTENDED_SYS_STATE, the height over its local origin.
        airborne = (tel.landed_state in ("IN_AIR", "TAKEOFF", "LANDING")
                    or (tel.landed_state == "UNDEFINED" and tel.pos_enu[2] > AIRBORNE_M))
        if not tel.armed:
            return f"disarmed ({tel.mode}, landed state {tel.landed_state})"
        if not airborne:
            return f"armed on the ground ({tel.mode}, landed state {tel.landed_state})"
        if tel.mode not in strategy.takeover_modes:
            return f"in {tel.mode}, not a mode to take over from ({', '.join(sorted(strategy.takeover_modes))})"
        return None

    @staticmethod
    def _external(link) -> bool:
        """Armed in the mode that follows external setpoints (True for links without a strategy)."""
        strategy = getattr(link, "strategy", None)
        if strategy is None:
            return True
        tel = link.telemetry()
        return bool(tel.armed and tel.mode == strategy.offboard_mode)

    def arm_all(self) -> None:
        self.each("arm", lambda link: link.arm())

    def hold_all(self) -> None:
        """Stream each vehicle's current position as its setpoint (released vehicles: skipped)."""
        self._watch = False
        self.each("hold", lambda link: None if self._is_released(link) else link.hold_here())

    def land_all(self) -> None:
        """LAND every vehicle, except those released by a failsafe (landed already, or in a mode
        an autopilot failsafe or a pilot chose), those already disarmed and silent ones."""
        self._watch = False

        def land(link):
            if self._is_released(link) or not self._talking(link):
                return  # a silent vehicle (dead link or process) cannot be commanded
            tel = link.telemetry()
            if not tel.armed and link.strategy is not None and tel.mode != "UNKNOWN":
                return  # on the ground and disarmed: nothing to land (NAV_LAND would be denied)
            link.land()
        self.each("land", land)

    def _is_released(self, link) -> bool:
        return bool(self.released[self.links.index(link)])

    def _check_failsafe(self) -> None:
        """Release vehicles that left external control on their own (see the module doc)."""
        if not self._watch:
            return
        for i, link in enumerate(self.links):
            strategy = getattr(link, "strategy", None)
            if self.released[i] or strategy is None:
                continue
            tel = link.telemetry()
            external = tel.armed and tel.mode == strategy.offboard_mode
            if external:
                self._engaged[i] = True
                continue
            if not self._engaged[i] or tel.mode == "UNKNOWN":
                continue
            if tel.armed and tel.mode == getattr(link, "commanded_mode", None):
                self._engaged[i] = False   # we asked for it (land, hold): not a failsafe
                continue
            self.released[i] = True
            try:
                link.stop_streaming()
            except AttributeError:
                pass
            hold = tel.armed and tel.mode == strategy.hold_mode
            link.note("failsafe", f"left {strategy.offboard_mode} for {tel.mode}"
                      f"{'' if tel.armed else ' (disarmed)'} without a request: released"
                      f"{', landing it' if hold else ', left alone'}")
            if hold:
                self._pool.submit(self._land_released, link)

    def retire(self, i: int, reason: str) -> None:
        """Take vehicle i out of the formation for good and land it (low battery, a failure): it
        is released like a vehicle that failed safe, so it is never commanded into formation again."""
        if self.released[i]:
            return
        self.released[i] = True
        link = self.links[i]
        link.note("retired", f"{reason}: landing it")
        self._pool.submit(self._land_released, link)

    @staticmethod
    def _land_released(link) -> None:
        try:
            link.land()
        except Exception as e:  # recorded; the vehicle keeps its failsafe hold
            link.note("land_error", str(e))

    def wait_disarmed(self, timeout_s: float = 60.0) -> None:
        """Wait until every vehicle still talking is disarmed (a silent one is reported, not awaited)."""
        self.each("wait disarmed", lambda link: self._talking(link) and
                   link.wait_until(lambda t: not t.armed, timeout_s, "disarmed"))

    def start_clock(self) -> None:
        """Mission time 0 = every vehicle's clock now (clock_aligned_now, at one wall instant).

        Not each vehicle's latest position: how old that is differs per vehicle (which frames
        the receive threads took in so far, which the link lost or delayed), and a vehicle whose
        mission clock is off by 20 ms flies its formation slot 0.1 m off at 5 m/s."""
        # a position and an attitude sample both at or before the start instant
        for lk in self.links:
            lk.wait_until(lambda t, lk=lk: math.isfinite(t.pos_clock_s)
                          and math.isfinite(lk.sample_at(t.pos_clock_s)[2]), 5.0, "a local position and an attitude")
        self._reset_clocks(np.array([lk.clock_aligned_now() for lk in self.links]))
        self._t = 0.0
        for link in self.links:
            link.reset_setpoint_gap()  # measured from here: set-up pauses are not gaps
            link.note("mission_start")
        self._watch = True
        self._check_failsafe()

    def _reset_clocks(self, t0_boot_s: np.ndarray) -> None:
        """Mission time 0 at each vehicle's clock t0_boot_s, nothing re-anchored yet."""
        self.t0_boot_s = t0_boot_s
        self.clocks = [ClockMap(float(t0)) for t0 in t0_boot_s]   # mission time <-> each vehicle's clock
        self._offset_s = np.zeros(self.n)              # each clock map's current offset (advance_to reads it per sample)
        self._lead_min = np.full(self.n, np.nan)      # each vehicle's least lead since it is ahead
        self._skewed = np.zeros(self.n, dtype=bool)    # its clock runs faster: re-anchored whenever ahead

    # ------------------------------------------------------------------ Fleet protocol
    def _clock_ok(self):
        if not np.all(np.isfinite(self.t0_boot_s)):
            self.start_clock()

    def state(self) -> FleetState:
        self._clock_ok()
        return self._sample(self._t)

    def _sample(self, t: float) -> FleetState:
        pos = np.full((self.n, 3), np.nan)
        vel = np.full((self.n, 3), np.nan)
        tilt = np.full(self.n, np.nan)
        healthy = np.zeros(self.n, dtype=bool)
        battery = np.full(self.n, np.nan)
        clocks = np.full(self.n, np.nan)
        for i, link in enumerate(self.links):
            battery[i] = link.battery_fraction
            target = self.t0_boot_s[i] + self._offset_s[i] + t
            p, v, a, clock = link.sample_at(target)
            clocks[i] = clock
            pos[i] = p + self.origins_enu[i]
            vel[i] = v
            tilt[i] = a
            fresh = math.isfinite(clock) and self._talking(link)   # slow is alive; silent is not
            healthy[i] = (fresh and not link.lost and not self.released[i] and bool(np.all(np.isfinite(p)))
                          and bool(np.all(np.isfinite(v))) and math.isfinite(a))
        for i in np.flatnonzero(~healthy & ~self._lost_marked):
            self._lost_marked[i] = True
            self.links[i].note("unhealthy", f"no fresh finite telemetry at mission t={t:.2f} s")
        self._lost_marked &= ~healthy  # noted again if it recovers and is lost once more
        faults = tuple(", ".join(link.sensors_failing) for link in self.links)
        return FleetState(t=t, pos=pos, vel=vel, tilt=tilt, healthy=healthy, battery=battery, faults=faults,
                          clock=clocks)

    def send(self, sp: FleetSetpoint) -> None:
        pos = np.asarray(sp.pos, dtype=float)
        vel = np.asarray(sp.vel, dtype=float)
        acc = np.asarray(sp.acc, dtype=float)
        for name, a in (("pos", pos), ("vel", vel), ("acc", acc)):
            if a.shape != (self.n, 3):
                raise ValueError(f"FleetSetpoint.{name} must have shape ({self.n}, 3), got {a.shape}")
        local = pos - self.origins_enu
        for i, link in enumerate(self.links):
            if not np.all(np.isfinite(local[i])) or self.released[i]:
                continue  # NaN row, or failed safe: do not command this vehicle
            v = vel[i] if np.all(np.isfinite(vel[i])) else None
            a = (acc[i] if self.use_acc and v is not None and np.all(np.isfinite(acc[i]))
                 and getattr(getattr(link, "strategy", None), "acceleration_feedforward", True) else None)
            if v is not None:
                # Latency compensation: the setpoint is for mission time self._t, but the vehicle
                # is already further on its clock (our compute + the link); move the position along
                # its own feed-forward to the vehicle's estimated now. The velocity stays: moved by
                # the acceleration too it could pass the coordinator's speed cap.
                age = link.clock_now() - (self.t0_boot_s[i] + self._offset_s[i] + self._t)
                local[i], _ = carry(local[i], v, a if a is not None else np.zeros(3), age, MAX_LEAD_S)
                if a is not None and self.drag_per_s[i] > 0:
                    a = a + self.drag_per_s[i] * v   # the thrust the drag at this speed takes
            try:
                link.send_setpoint(pos_enu=local[i], vel_enu=v, acc_enu=a)
            except LinkError as e:  # one vehicle's link trouble must not stop the others
                link.note("setpoint_error", str(e))

    def _talking(self, link) -> bool:
        """Heard a position within stale_s of the vehicle's own clock (silence at its clock rate)."""
        silence = link.clock_now() - link.pos_clock_s
        return math.isfinite(silence) and silence <= self.stale_s

    def advance_to(self, t: float) -> FleetState:
        """Block until every vehicle that is still alive reported a position at mission time t.

        Returns the state at t, or (when the vehicles are already more than max_lag_s past t:
        the caller is slower than the vehicles' clock) at their latest common instant; the
        returned state's t says which.
        """
        self._clock_ok()
        last_progress = time.monotonic()
        best = -math.inf
        with self._cv:
            while True:
                # cheap reads, no snapshots: this runs on every position sample of every vehicle
                mts = np.array([link.pos_clock_s for link in self.links]) - self.t0_boot_s - self._offset_s
                mts = np.where(np.isfinite(mts), mts, -np.inf)
                # Waited for: every vehicle not yet at t that is still talking (silent for at most
                # stale_s of its own clock). A slow vehicle - a sim process that fell behind the
                # others under speedup - is waited for; a silent one is not.
                behind = [(i, float(mts[i])) for i, link in enumerate(self.links)
                          if not link.lost and mts[i] < t - 1e-6 and self._talking(link)]
                if not behind:
                    live = [link for link in self.links if not link.lost]
                    if not live or any(self._talking(link) for link in live):
                        break
                    # Nobody talking (a link outage): mission time is the vehicles' clock, so it
                    # waits for them instead of running free through the outage.
                    if time.monotonic() - last_progress > self.progress_timeout_s:
                        raise LinkTimeout(f"no vehicle heard for {self.progress_timeout_s:g} s before "
                                          f"mission t={t:.3f} s")
                    self._cv.wait(0.05)
                    continue
                progress = min(mt for _, mt in behind)
                if progress > best:
                    best = progress
                    last_progress = time.monotonic()
                elif time.monotonic() - last_progress > self.progress_timeout_s:
                    names = ", ".join(self.links[i].name for i, _ in behind)
                    raise LinkTimeout(f"vehicle clocks stopped before mission t={t:.3f} s "
                                      f"({names}: no new position for {self.progress_timeout_s:g} s)")
                self._cv.wait(0.05)
        # Every live vehicle is past t. If even the slowest is far past it, the coordinator is
        # not keeping up with the vehicles: sample their latest common instant instead of old
        # history, so it steers on fresh positions (the tlog and the replay are unaffected).
        alive = np.array([not link.lost and self._talking(link) for link in self.links])
        common = mts[alive].min() if alive.any() else t
        if common - t > self.max_lag_s:
            self.lag_jumps += 1
            self.max_lag_seen_s = max(self.max_lag_seen_s, common - t)
            t = common
        # A vehicle whose clock runs faster than the others' is re-anchored (see contracts.clockmap):
        # one whose lead grew by CLOCK_DRIFT_S while it stayed ahead. A lead that comes and goes is
        # the others' telemetry arriving late (jitter), one that stays put is a process that once
        # stalled: both are waited out, not skipped, so no vehicle's history is jumped over.
        lead = mts - t
        ahead = alive & (lead > self.max_lag_s)
        self._lead_min = np.where(ahead, np.fmin(self._lead_min, lead), np.nan)
        faster = ahead & ((lead - self._lead_min >= CLOCK_DRIFT_S) | self._skewed) & self.reanchor_clocks
        for i in np.flatnonzero(faster):
            if not self._skewed[i]:
                self._skewed[i] = True
                self.links[i].note("clock_ahead", f"clock {lead[i]:.3f} s ahead of the fleet's at mission t={t:.2f} s: "
                                                  "re-anchored onto its latest position (and each time again)")
            self.clocks[i].skip(t, float(lead[i]))
            self._offset_s[i] = self.clocks[i].offset_s
        self._t = t
        self._check_failsafe()
        return self._sample(t)

    def timing_stats(self) -> dict:
        """How often advance_to found the vehicles ahead of the requested time by > max_lag_s, and
        each vehicle's clock re-anchoring (sysid -> skips, total offset s)."""
        return {"lag_jumps": self.lag_jumps, "max_lag_s": self.max_lag_seen_s, "max_lag_allowed_s": self.max_lag_s,
                "clock_skips": {str(lk.sysid): {"skips": len(c.steps), "offset_s": c.offset_s}
                                for lk, c in zip(self.links, self.clocks) if c.steps}}

    # ------------------------------------------------------------------ reporting
    def events(self) -> list[dict]:
        """Every link event with mission time (of its vehicle clock), vehicle index and sysid."""
        out = []
        for i, link in enumerate(self.links):
            clock = self.clocks[i]
            for ev in list(link.events):
                t = (float(clock.mission(ev.clock_s)) if math.isfinite(clock.t0_s) and math.isfinite(ev.clock_s)
                     else None)
                out.append({"t": t, "t_wall": ev.t_wall, "vehicle": i, "sysid": ev.sysid,
                            "event": ev.name, "detail": ev.detail})
        out.sort(key=lambda e: e["t_wall"])
        return out

    def link_stats(self) -> dict[str, dict]:
        return {str(link.sysid): link.stats.as_dict() for link in self.links}

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        closed = set()
        for link in self.links:
            conn = getattr(link, "conn", None)
            target = conn if conn is not None else link
            if id(target) not in closed:
                closed.add(id(target))
                target.close()

    def __enter__(self) -> "LinkFleet":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def origin_from_global(ref_lla: Sequence[float], global_lla: np.ndarray, pos_ned: np.ndarray) -> np.ndarray:
    """A vehicle's local origin in the common ENU frame (centred on ref_lla), from one paired
    GLOBAL_POSITION_INT (lat, lon, alt AMSL) and LOCAL_POSITION_NED sample."""
    global_ned = geodetic_to_ned_offset(ref_lla[0], ref_lla[1], ref_lla[2], np.asarray(global_lla, dtype=float))
    return ned_to_enu(global_ned - np.asarray(pos_ned, dtype=float))

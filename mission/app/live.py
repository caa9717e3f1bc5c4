"""Flying a scenario over MAVLink: `formation run` (built-in vehicles) and `formation fly` (any).

Sequence: connect -> wait for a position fix -> align frames -> engage (PX4: armed in OFFBOARD on
the ground; ArduPilot: GUIDED + NAV_TAKEOFF) -> [fly: assemble onto the start slots] -> mission
-> land -> wait disarmed. Every message in and out goes to DIR/flight.tlog; DIR/flight.json is
the sidecar replay needs. The report's flight metrics are computed from the tlog (mission.app.replay),
so `formation replay DIR/flight.tlog` gives the same numbers. Ctrl-C lands the vehicles first.

`fly` flies about an origin (_origin: --origin, the config's, else the first vehicle's
HOME_POSITION) and arms nothing unless every vehicle, start slot, goal and obstacle lies within
the fence's bounds about it (BeyondBounds); it sets each vehicle's own reaction to a lost
coordinator (failsafe.coordinator_lost). Once arming began, any error - a vehicle refusing,
the assembly timing out, a link failing, Ctrl-C - lands every armed vehicle (its hold where LAND
fails) and waits until they are disarmed before the error goes on.

`fly --resume` replaces engage + assembly with LinkFleet.take_over (vehicles a lost coordinator
left holding in the air: back to OFFBOARD/GUIDED, never armed) and flies the mission from where
they are; `fly --land-only` only lands every armed vehicle.

Security and fence come from the scenario: with ``security`` every link signs (MAVLink 2 signing,
LinkConfig.signing_key; the key is never logged), with ``geofence`` each vehicle's own fence is
set by parameter (PX4 GF_*, ArduPilot FENCE_*) before it is engaged, and every setpoint the
coordinator sends (assembly included) is clamped into the fence (mission.method.geofence).
"""
from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from bridge.errors import LinkError
from bridge.fault_proxy import FaultProxy, Impairment, Route
from bridge.fleet import FleetError, LinkFleet, TakeOverRefused, open_links
from bridge.linkapi import MODES_BY_NAME, PARAMS
from bridge.linkcore import LinkConfig
from bridge.tlog import TlogWriter, direction_of, read_tlog
from contracts.constants import PX4_LISTEN_OFFSET
from contracts.fleet import FleetSetpoint
from mission.app.launcher import SimVehicles
from mission.app.outputs import write_outputs
from mission.app.replay import FlightMeta, meta_path_for, trajectory_from_tlog
from mission.app.report import write_json_atomic
from mission.app.runner import FleetWatch, fly_mission, sanitize
from mission.config.types import Scenario
from mission.method.assembly import assign_slots, plan_assembly
from mission.method.geofence import Geofence, SetpointFence, beyond_bounds, fence_items
from mission.method.guard import SeparationGuard
from mission.method.registry import make_controller, warm_up

ASSEMBLY_TOLERANCE_M = 0.3
# A vehicle with no fresh position for this long (vehicle seconds) is unhealthy;
# the runner drops it from the formation LOST_AFTER_S later.
STALE_S = 0.75


def _say(msg: str) -> None:
    print(f"formation: {msg}", file=sys.stderr, flush=True)


class BeyondBounds(Exception):
    """A vehicle or a mission item is beyond the fence's bounds about the origin; nothing was armed."""


def setpoint_timing(tlog: Path, meta: FlightMeta, t_end_s: float | None) -> dict:
    """Per vehicle, over the mission (its own clock, mapped by meta.clock_map, to t_end_s): setpoints sent, their
    wall rate and the largest gap between two, in wall and in vehicle seconds. Each outgoing
    setpoint is put on the vehicle's clock by the latest time_boot_ms the tlog heard from it before:
    what the vehicle saw, whatever speedup the machine achieved (wall gap x requested speedup is not,
    on a loaded host)."""
    sysids = meta.sysids
    clock: dict[int, float] = {}
    wall: dict[int, list[float]] = {s: [] for s in sysids}
    vehicle: dict[int, list[float]] = {s: [] for s in sysids}   # the vehicle's own clock
    for rec in read_tlog(tlog, types={"LOCAL_POSITION_NED", "ATTITUDE", "SET_POSITION_TARGET_LOCAL_NED"}):
        m = rec.msg
        if direction_of(m) == "out":
            s = m.target_system
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and s in clock:
                wall[s].append(rec.t)
                vehicle[s].append(clock[s])
        elif m.get_srcSystem() in wall:
            clock[m.get_srcSystem()] = max(clock.get(m.get_srcSystem(), 0.0), m.time_boot_ms * 1e-3)
    out = {}
    for i, s in enumerate(sysids):
        w, v = np.asarray(wall[s]), np.asarray(vehicle[s])
        t = meta.clock_map(i).mission(v)
        during = (t >= 0.0) & (t <= (t_end_s if t_end_s is not None else np.inf))
        w, v = w[during], v[during]
        span = w[-1] - w[0] if w.size > 1 else 0.0
        out[str(s)] = {"setpoints_sent": int(w.size),
                       "rate_hz_wall": float(w.size / span) if span > 0 else None,
                       "max_gap_s_wall": float(np.diff(w).max()) if w.size > 1 else 0.0,
                       "max_gap_s_vehicle": float(np.diff(v).max()) if v.size > 1 else 0.0}
    return out


def _configure_onboard(fleet: LinkFleet, scenario: Scenario, *, coordinator_loss: bool) -> None:
    """Set each vehicle's own parameters, the vehicles in parallel (over a lossy link a parameter
    takes a few round trips, one vehicle after another it took 12 s for three):
    - velocity limits above the reference's (as `--fast` does), so the autopilot never clips a
      reference the coordinator already made feasible;
    - the scenario's geofence as a backstop containing the fence the coordinator clamps to (see
      Geofence.onboard_limits);
    - with ``coordinator_loss``, what the vehicle does by itself once the coordinator is gone
      (failsafe.coordinator_lost).
    Reads each vehicle's uncompensated drag where its airframe publishes it (fleet.drag_per_s)."""
    xy, up, dn = scenario.limits.onboard_velocity_limits()
    fence = Geofence.from_spec(scenario.geofence)
    if fence is not None:
        alt, dist = fence.onboard_limits(fleet.origins_enu)
    action = scenario.failsafe.coordinator_lost

    def configure(link) -> None:
        if PARAMS not in link.capabilities:
            link.note("params_skipped", "onboard velocity limits, geofence and coordinator-loss action left at "
                      "the autopilot's values (the coordinator's clamp only)")
            return
        for name, value in link.strategy.velocity_limit_params(xy, up, dn).items():
            link.set_param(name, value)
        i = fleet.links.index(link)
        fleet.drag_per_s[i] = link.strategy.uncompensated_drag_per_s(link.get_param)
        if fleet.drag_per_s[i] > 0:
            link.note("drag_feedforward", f"{fleet.drag_per_s[i]:g} m/s^2 per m/s (the airframe's, "
                      "uncompensated onboard): fed forward and budgeted in the reference's tilt")
        if fence is not None:
            params = link.strategy.fence_params(float(alt[i]), float(dist[i]), fence.action)
            for name, value in params.items():
                link.set_param(name, value)
            link.note("geofence", ", ".join(f"{k}={v:g}" for k, v in params.items()))
        if coordinator_loss:
            params = link.strategy.coordinator_loss_params(action)
            for name, value in params.items():
                link.set_param(name, value)
            link.note("coordinator_lost", f"{action}: " + ", ".join(f"{k}={v:g}" for k, v in params.items()))

    fleet.each("setting the onboard parameters", configure)


def _origin(fleet: LinkFleet, scenario: Scenario, origin, spawned: bool) -> tuple[tuple, str]:
    """The scenario frame's geodetic origin and where it came from."""
    if spawned:
        return scenario.sim.home, "sim.home (the built-in vehicles' home)"
    if origin is not None:
        return tuple(origin), "--origin"
    if scenario.origin is not None:
        return scenario.origin, f"{scenario.source} (origin / sim.home)"
    first = fleet.links[0]   # the lowest system id
    tel = first.wait_until(lambda t: np.all(np.isfinite(t.home_lla)), 10.0,
                           "HOME_POSITION (the origin of the scenario frame)")
    return tuple(float(v) for v in tel.home_lla), f"vehicle {first.sysid}'s HOME_POSITION"


def _check_bounds(fleet: LinkFleet, scenario: Scenario, origin: tuple, slot_alt_m: float) -> None:
    """BeyondBounds naming the first vehicle (where it is now) or mission item beyond the fence's
    bounds about the origin (fence enabled or not): a wrong origin flies a fleet far away."""
    items = [(f"vehicle {lk.sysid}", lk.telemetry().pos_enu + fleet.origins_enu[i]) for i, lk in enumerate(fleet.links)]
    items += [(f"start {name}" if name.startswith("slot") else name, p) for name, p in fence_items(scenario, slot_alt_m)]
    at = f"the origin ({origin[0]:.2f},{origin[1]:.2f},{origin[2]:.0f})"
    for name, point in items:
        beyond = beyond_bounds(scenario.geofence, point)
        if beyond is not None:
            raise BeyondBounds(f"{name} is {beyond.replace('the origin', at, 1)}; nothing armed")


def _hold_instead(link, land_error: Exception) -> str:
    """Where LAND failed: the autopilot's hold, else its RTL (said on stderr); returns what was done."""
    strategy = link.strategy
    tries = [(strategy.hold_mode, link.hold)]
    if MODES_BY_NAME in link.capabilities:   # MAVSDK: hold() and land(), no mode by name
        tries.append((strategy.rtl_mode, lambda: link.set_mode(strategy.rtl_mode)))
    error = land_error
    for mode, switch in tries:
        try:
            switch()
        except Exception as e:   # tried in turn; the last one is reported
            error = e
            continue
        link.stop_streaming()
        _say(f"vehicle {link.sysid}: LAND failed ({str(land_error)[:200]}): switched to {mode} instead")
        return f"LAND failed, {mode} instead"
    return f"LAND and {' and '.join(m for m, _ in tries)} failed ({str(error)[:200]})"


def _land_after_error(fleet: LinkFleet, speedup: float, error: BaseException) -> None:
    """No error once arming began leaves a vehicle without a plan: LAND every armed one (its hold
    where LAND fails) and wait until each is disarmed; one line per vehicle says what was done."""
    why = "interrupted" if isinstance(error, KeyboardInterrupt) else f"{str(error)[:300] or type(error).__name__}"
    _say(f"{why}; landing every armed vehicle")
    done = {lk.sysid: "LAND" if lk.telemetry().armed else "was not armed" for lk in fleet.links}
    for i, link in enumerate(fleet.links):
        if fleet.released[i]:
            done[link.sysid] = f"left to its own failsafe ({link.telemetry().mode})"
        elif link.lost:
            done[link.sysid] = "silent: not commanded"
    try:
        fleet.land_all()
    except FleetError as e:
        for link in fleet.links:
            if link.sysid in e.failures:
                done[link.sysid] = _hold_instead(link, e.failures[link.sysid])
    try:
        fleet.wait_disarmed(timeout_s=max(60.0, 120.0 / speedup))
    except LinkError:
        pass   # the lines below say which vehicles are still armed
    for link in fleet.links:
        tel = link.telemetry()
        _say(f"vehicle {link.sysid}: {done[link.sysid]}; " + (f"still armed in {tel.mode}" if tel.armed else "disarmed"))


class AssemblyAborted(RuntimeError):
    """A vehicle cannot be flown onto its start slot (it failed safe, went silent, reports a failing
    sensor, ran off...): the assembly stops and every armed vehicle is landed."""


def _assemble(fleet: LinkFleet, scenario: Scenario, altitude_m: float, layer_spacing_m: float,
              timeout_s: float) -> Scenario:
    """Fly the vehicles onto the scenario's start slots; returns the scenario with slots permuted so
    vehicle i owns slot i. Watched like the mission (FleetWatch; a vehicle leaving GUIDED/OFFBOARD
    on its own) - any trouble aborts it - and guarded like the mission (SeparationGuard on the
    measured positions: the assembly plan keeps the slots' paths apart, not the vehicles)."""
    state = sanitize(fleet.advance_to(fleet.state().t + 0.1))
    slots = scenario.vehicles.spawn + np.array([0.0, 0.0, altitude_m])
    plan = plan_assembly(state.pos, slots, layer_base_m=altitude_m + layer_spacing_m,
                         layer_spacing_m=layer_spacing_m)
    _say(f"assembly: vehicle -> slot {plan.slot_of_vehicle.tolist()}")
    zero = np.zeros((fleet.n, 3))
    fence = SetpointFence.from_scenario(scenario)
    watch = FleetWatch(scenario, fleet.n)
    guard = SeparationGuard(scenario.failsafe.separation_guard_m)
    everyone = np.ones(fleet.n, dtype=bool)
    for k, waypoints in enumerate(plan.phases):
        if fence is not None:   # the assembly's waypoints obey the fence too
            waypoints = fence.apply(FleetSetpoint(pos=waypoints, vel=zero, acc=zero), 0.0, []).pos
        t_start = wall = time.monotonic()
        t = state.t
        while True:
            trouble = [f"vehicle {fleet.sysids[i]}: {why}" for i, why, _ in watch.leaving(state, everyone, state.t)]
            trouble += [f"vehicle {fleet.sysids[i]}: left {fleet.links[i].strategy.offboard_mode} on its own "
                        f"({fleet.links[i].telemetry().mode})" for i in np.flatnonzero(fleet.released)]
            if trouble:
                raise AssemblyAborted(f"assembly phase {k + 1}/3 aborted: {'; '.join(trouble)}")
            events: list[dict] = []
            sp = guard.apply(state, FleetSetpoint(pos=waypoints, vel=zero, acc=zero), state.healthy, state.t, events)
            for e in events:
                fleet.links[e["vehicle"]].note(e["event"], e["detail"])
                _say(f"assembly: {e['detail']}")
            fleet.send(sp)
            t += 1.0 / scenario.rate_hz
            state = sanitize(fleet.advance_to(t))
            if np.all(np.linalg.norm(state.pos - waypoints, axis=1) <= ASSEMBLY_TOLERANCE_M):
                break
            if time.monotonic() - t_start > timeout_s:
                far = np.linalg.norm(state.pos - waypoints, axis=1)
                raise TimeoutError(f"assembly phase {k + 1}/3 not reached within {timeout_s:g} s "
                                   f"(distances {np.round(far, 2).tolist()} m)")
        _say(f"assembly phase {k + 1}/3 done in {time.monotonic() - wall:.1f} s wall")
    perm = plan.slot_of_vehicle
    spawn = slots[perm]
    formation = dataclasses.replace(scenario.formation, offsets=scenario.formation.offsets[perm])
    vehicles = dataclasses.replace(scenario.vehicles, spawn=spawn)
    return dataclasses.replace(scenario, formation=formation, vehicles=vehicles)


def _resume_slots(scenario: Scenario, pos: np.ndarray) -> Scenario:
    """The scenario with formation slots permuted so vehicle i owns the slot nearest its place in
    the formation it is flying (shapes compared about their centroids): a resumed flight need not
    be in config order (an assembled one was not), and swapping places mid-air crosses paths."""
    offsets = scenario.formation.offsets
    perm = assign_slots(pos - pos.mean(axis=0), offsets - offsets.mean(axis=0))
    return dataclasses.replace(scenario, formation=dataclasses.replace(scenario.formation, offsets=offsets[perm]))


def _land(fleet: LinkFleet, speedup: float, command: bool = True) -> str | None:
    """LAND the vehicles (command=False: already commanded) and wait until every one still talking
    is disarmed; returns what went wrong (reported; the flight's outputs are still written)."""
    try:
        if command:
            fleet.land_all()
        fleet.wait_disarmed(timeout_s=max(60.0, 120.0 / speedup))
        _say("all vehicles landed and disarmed")
        return None
    except LinkError as e:
        _say(f"landing incomplete: {str(e)[:300]}")
        return str(e)


def fly_over_links(scenario: Scenario, out_dir: Path, endpoints: list[str], *, spawned: bool,
                   speedup: float, backend: str, overrides: dict, link_cfg: LinkConfig = LinkConfig(),
                   assemble_alt_m: float | None = None, progress=None, resume: str | None = None,
                   ready_timeout_s: float = 30.0, origin: tuple | None = None,
                   assemble_timeout_s: float = 120.0, plots: bool = True) -> dict:
    """resume=None: engage from the ground; "fly": take the vehicles over in the air and fly the
    mission (TakeOverRefused, after landing the airborne ones, if not every vehicle can be taken);
    "land": land every armed vehicle and return {"landed": sysids, "landing_error": ...}.
    origin: (lat, lon, alt) of the scenario frame (--origin), before the config's (see _origin)."""
    if resume not in (None, "fly", "land"):
        raise ValueError(f"resume must be None, 'fly' or 'land', got {resume!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    tlog_path = out_dir / "flight.tlog"
    n = scenario.vehicles.count
    # an autopilot still settling (TEMPORARILY_REJECTED) is asked again as long as we wait for it
    link_cfg = dataclasses.replace(link_cfg, busy_retry_s=max(link_cfg.busy_retry_s, ready_timeout_s))
    if scenario.security.signing_key is not None and link_cfg.signing_key is None:
        link_cfg = dataclasses.replace(link_cfg, signing_key=scenario.security.signing_key)
    # ArduPilot's GCS failsafe (FS_GCS_TIMEOUT) counts in the vehicle's time: one heartbeat per
    # vehicle second at any sim speedup
    link_cfg = dataclasses.replace(link_cfg, gcs_heartbeat_hz=max(link_cfg.gcs_heartbeat_hz, speedup))
    compile_s = time.monotonic()
    warm_up(scenario)   # before any vehicle is armed: a kernel's first call can take seconds
    if time.monotonic() - compile_s > 2.0:
        _say(f"coordinator compiled in {time.monotonic() - compile_s:.0f} s (numba caches it for the next runs)")
    with TlogWriter(tlog_path) as tlog:
        _say(f"connecting to {n} vehicle(s) on {', '.join(endpoints[:3])}{' ...' if len(endpoints) > 3 else ''}")
        links = open_links(endpoints, n, backend=backend, cfg=link_cfg, tlog=tlog, timeout_s=ready_timeout_s)
        # A coordinator more than two cycles behind its vehicles steers on their latest instant
        # instead of replaying the backlog: stale setpoints would reach the vehicles in a burst.
        # Real SITL fleets pace their clocks apart (lockstep PX4 behind its speed factor, ArduCopter
        # on its own): `fly` re-anchors a vehicle whose clock runs ahead (bridge.fleet).
        fleet = LinkFleet(links, spawn_enu=scenario.vehicles.spawn if spawned else None,
                          max_lag_s=2.0 / scenario.rate_hz, stale_s=STALE_S, reanchor_clocks=not spawned)
        rescue = False   # set once arming begins: from then on an error lands every armed vehicle
        try:
            # a resumed or landing flight finds its vehicles armed: their pre-arm checks do not matter
            fleet.wait_ready(ready_timeout_s, rate_hz=max(link_cfg.stream_rate_hz, scenario.rate_hz),
                             prearm=resume is None, say=_say)
            if resume == "land":
                armed = [lk.sysid for lk in fleet.links if lk.telemetry().armed]
                _say(f"landing vehicle(s) {armed}" if armed else "no vehicle armed: nothing to land")
                return {"landed": armed, "landing_error": _land(fleet, speedup), "tlog": tlog_path.name}
            origin, origin_from = _origin(fleet, scenario, origin, spawned)
            _say(f"origin {origin[0]:.7f},{origin[1]:.7f},{origin[2]:.2f} from {origin_from}")
            fleet.home_lla = origin
            fleet.align()
            assembling = assemble_alt_m is not None and resume is None
            _check_bounds(fleet, scenario, origin, assemble_alt_m if assembling else 0.0)
            # `run`'s built-in vehicles keep the simulator's coordinator-loss action (hold; after an
            # outage the coordinator lands them)
            _configure_onboard(fleet, scenario, coordinator_loss=not spawned)
            rescue = True
            if resume == "fly":
                _say("vehicles ready; taking over (offboard/guided from their hold in the air, no arming)")
                try:
                    fleet.take_over()
                except TakeOverRefused as e:
                    _say(f"not resuming: {str(e)[:1000]}; landing vehicle(s) {e.landed}")
                    e.landing_error = e.landing_error or _land(fleet, speedup, command=False)
                    raise
                fleet.start_clock()
                scenario = _resume_slots(scenario, fleet.state().pos)
            else:
                _say("vehicles ready; engaging (arm + offboard/guided)")
                fleet.engage(takeoff_alt_m=2.0)
            if assembling:
                fleet.start_clock()
                scenario = _assemble(fleet, scenario, assemble_alt_m, layer_spacing_m=2.0,
                                     timeout_s=assemble_timeout_s)
            fleet.start_clock()
            meta = FlightMeta(config=scenario.source, overrides=overrides, sysids=fleet.sysids,
                              origins_enu=fleet.origins_enu.tolist(), t0_boot_s=fleet.t0_boot_s.tolist(),
                              rate_hz=scenario.rate_hz, offsets=scenario.formation.offsets.tolist())
            meta.save(meta_path_for(tlog_path))
            controller = make_controller(scenario, fleet.state().pos, drag_per_s=fleet.drag_per_s)
            _say(f"mission started ({scenario.method}, {n} vehicles, {scenario.rate_hz:g} Hz)")
            wall0 = time.monotonic()
            interrupted = False
            try:
                live = fly_mission(scenario, fleet, controller, progress=progress)
            except KeyboardInterrupt:
                interrupted = True
                live = None
            wall = time.monotonic() - wall0
            if progress is not None and hasattr(progress, "done"):
                progress.done()
            t_end = float(live.t[-1]) if live is not None else float(fleet.state().t)
            # the sidecar is complete before landing: a landing that goes wrong loses no flight
            meta = dataclasses.replace(meta, t_end_s=t_end, events=list(live.events if live else ()),
                                       clock_steps=[c.as_list() for c in fleet.clocks],
                                       step_ms=(live.step_ms.tolist() if live is not None else []),
                                       segments=[seg.as_dict() for seg in (live.segments if live else ())])
            meta.save(meta_path_for(tlog_path))
            _say("interrupted: landing all vehicles" if interrupted else "mission done; landing")
            landing_error = _land(fleet, speedup)
            meta = dataclasses.replace(meta, events=fleet.events() + meta.events)
            meta.save(meta_path_for(tlog_path))
            link_stats = fleet.link_stats()
        except BaseException as e:
            if rescue and not isinstance(e, TakeOverRefused):   # a refused take-over landed its own
                _land_after_error(fleet, speedup, e)
            raise
        finally:
            fleet.close()
    traj = trajectory_from_tlog(tlog_path, meta)
    mission_s = t_end
    extra = {
        "mode": "udp" if spawned else "fly",
        "resumed": resume == "fly",
        "backend": backend,
        "speedup": speedup,
        "interrupted": interrupted,
        "link_stats": link_stats,
        "setpoints": setpoint_timing(tlog_path, meta, t_end),
        "clock_skips": fleet.timing_stats()["clock_skips"],
        "realtime": {"mission_s_vehicle": mission_s, "mission_s_wall": wall,
                     "achieved_speedup": mission_s / wall if wall > 0 else None,
                     "requested_speedup": speedup,
                     "held": bool(wall > 0 and mission_s / wall >= 0.95 * speedup)},
        "tlog": tlog_path.name,
        "origin": {"lla": list(origin), "from": origin_from},
        "landing_error": landing_error,
    }
    if interrupted:
        raise KeyboardInterrupt
    return write_outputs(out_dir, traj, scenario, controller.edges, controller.desired, extra=extra, plots=plots)


RUN_READY_TIMEOUT_S = 30.0   # wall s for `formation run`'s own vehicles to stream and pass pre-arm


def run_live(scenario: Scenario, out_dir: Path, *, speedup: float, backend: str, overrides: dict,
             progress=None, link_faults: Impairment | None = None, plots: bool = True,
             sim_params: tuple[str, ...] = ()) -> dict:
    """`formation run`: start the built-in vehicles the scenario asks for and fly it over UDP;
    ``sim_params`` ("NAME=VALUE") are set on every vehicle at start (sim-vehicle --param).

    With ``link_faults`` a FaultProxy sits between the vehicles and the coordinator: the vehicles
    send to a port range above theirs, the proxy relays (impaired, in both directions) to the
    usual ports, and the coordinator is unchanged."""
    n, base = scenario.vehicles.count, scenario.sim.base_port
    proxy_base = base + 2 * max(PX4_LISTEN_OFFSET, n)
    extra = ("--target-port", str(proxy_base)) if link_faults is not None else ()
    extra += tuple(a for p in sim_params for a in ("--param", p))
    with contextlib.ExitStack() as stack:
        sims = stack.enter_context(SimVehicles(scenario, speedup, extra_args=extra))
        _say(f"started {n} simulated {scenario.sim.persona} vehicle(s) in {len(sims.procs)} process(es), "
             f"speedup {speedup:g}")
        proxy = None
        if link_faults is not None:
            routes = [Route(proxy_base + i, ("127.0.0.1", base + i)) for i in range(n)]
            proxy = stack.enter_context(FaultProxy(routes, uplink=link_faults, time_scale=speedup,
                                                   seed=scenario.seed))
            _say(f"fault proxy on ports {proxy_base}..{proxy_base + n - 1}: {link_faults}")
        urls = sorted({e.url for e in sims.endpoints()}, key=lambda u: int(u.rsplit(':', 1)[1]))
        # Through a lossy proxy every stream request and parameter takes several round trips: at
        # 20 % loss on a loaded host a vehicle's streams took 3-25 s to set up, past the 30 s wait
        # once ("not ready within 30 s"); the built-in vehicles are running, waiting longer is safe.
        ready_s = RUN_READY_TIMEOUT_S * (3.0 if link_faults is not None else 1.0)
        report = fly_over_links(scenario, out_dir, urls, spawned=True, speedup=speedup, backend=backend,
                                overrides=overrides, progress=progress, plots=plots, ready_timeout_s=ready_s)
        if proxy is not None:
            report["fault_proxy"] = {"impairment": dataclasses.asdict(link_faults), "routes": proxy.stats()}
            write_json_atomic(out_dir / "report.json", report)
        return report

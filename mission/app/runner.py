"""The one mission loop, for every backend (in-process physics, MAVLink over UDP, ...).

A backend implements `contracts.fleet.Fleet`; a `contracts.controller.Controller` (the APF +
constraint-dynamics `Coordinator` or a baseline) maps `FleetState` -> `FleetSetpoint`. Time is the
vehicles' clock, never wall time.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from contracts.controller import Controller
from contracts.fleet import Fleet, FleetState
from mission.config.types import Scenario
from mission.method.geofence import SetpointFence
from mission.method.guard import SeparationGuard
from mission.method.trajectory import FormationSegment, Trajectory

# Recording continues this long after every vehicle is within goal tolerance, so settle time
# ("within tolerance from then on") is meaningful.
SETTLE_HOLD_S = 3.0
# A vehicle unhealthy (no/non-finite telemetry) this long is lost: the formation reconfigures
# without it. Before that it is only not followed (a telemetry glitch is not a loss).
LOST_AFTER_S = 0.5


# Telemetry beyond these is garbage, not a vehicle: it is treated as unhealthy, never followed.
PLAUSIBLE_POS_M = 1e5
PLAUSIBLE_SPEED_MPS = 100.0


def sanitize(state: FleetState) -> FleetState:
    """Mark vehicles with non-finite or implausible telemetry unhealthy (their rows are ignored)."""
    with np.errstate(invalid="ignore", over="ignore"):
        plausible = (np.all(np.abs(state.pos) < PLAUSIBLE_POS_M, axis=1)
                     & (np.linalg.norm(state.vel, axis=1) < PLAUSIBLE_SPEED_MPS)
                     & (np.abs(state.tilt) <= np.pi))
    healthy = np.asarray(state.healthy, dtype=bool) & plausible
    if np.array_equal(healthy, state.healthy):
        return state
    return dataclasses.replace(state, healthy=healthy)


def _since(cond: np.ndarray, since: np.ndarray, t) -> np.ndarray:
    """Per vehicle: when ``cond`` last became true, on clock ``t`` (scalar or per vehicle; NaN while false)."""
    return np.where(cond, np.where(np.isnan(since), t, since), np.nan)


class FleetWatch:
    """Which vehicles must leave the formation, and why: no telemetry for LOST_AFTER_S; or, still
    talking, for failsafe.failure_time_s: lost control (tilted past failure_tilt_rad or sinking
    faster than failure_descent_mps: a motor failure), critical sensors reported failing
    (Telemetry.sensors_failing); at once: battery below failsafe.battery_low, or a position beyond
    the geofence's bounds (an estimate that ran off: real PX4 SIH starved of CPU ran km in
    seconds). The mission loop and `fly`'s assembly ask it every cycle."""

    def __init__(self, scenario: Scenario, n: int):
        self.fs = scenario.failsafe
        self.bounds = scenario.geofence
        self._unhealthy = np.full(n, np.nan)
        self._out_of_control = np.full(n, np.nan)
        self._faulty = np.full(n, np.nan)

    def leaving(self, state: FleetState, active: np.ndarray, t: float) -> list[tuple[int, str, bool]]:
        """(vehicle, why, commandable) for each active vehicle that must leave now; a vehicle
        not heard is not commandable (nothing would reach it)."""
        fs = self.fs
        bad = active & ~state.healthy
        self._unhealthy = _since(bad, self._unhealthy, t)   # silence: on mission time (its clock stopped)
        lost = bad & (t - self._unhealthy >= LOST_AFTER_S - 1e-9)
        flying = active & state.healthy
        # how long a vehicle has been in trouble: on its own clock (one running faster than the
        # fleet's is sampled where it is now, so mission time would stretch its trouble)
        own = np.where(np.isfinite(state.clock), state.clock, t) if state.clock is not None else np.full(len(active), t)
        with np.errstate(invalid="ignore"):
            tilted, sinking = state.tilt > fs.failure_tilt_rad, -state.vel[:, 2] > fs.failure_descent_mps
            self._out_of_control = _since(flying & (tilted | sinking), self._out_of_control, own)
            reported = np.array([bool(f) for f in state.faults]) if state.faults is not None else False
            self._faulty = _since(flying & reported, self._faulty, own)
            faulty = flying & (own - self._faulty >= fs.failure_time_s - 1e-9)
            astray = flying & ~faulty & ((np.hypot(state.pos[:, 0], state.pos[:, 1]) > self.bounds.max_distance_m)
                                         | (state.pos[:, 2] > self.bounds.max_altitude_m))
            failed = flying & ~faulty & ~astray & (own - self._out_of_control >= fs.failure_time_s - 1e-9)
            low = (flying & ~faulty & ~astray & ~failed
                   & (state.battery < fs.battery_low if state.battery is not None else False))
        reasons = [(lost, lambda i: "no telemetry"),
                   (faulty, lambda i: f"sensors failing: {state.faults[i]}"),
                   (astray, lambda i: f"position {np.hypot(*state.pos[i, :2]):.0f} m from the origin, "
                                      f"{state.pos[i, 2]:.0f} m up: beyond the geofence bounds"),
                   (failed, lambda i: (f"failure: tilt {state.tilt[i]:.2f} rad" if tilted[i] else
                                       f"failure: sinking at {-state.vel[i, 2]:.1f} m/s")),
                   (low, lambda i: f"battery low: {100 * state.battery[i]:.0f} %")]
        return [(int(i), why(i), mask is not lost) for mask, why in reasons for i in np.flatnonzero(mask)]


def fly_mission(scenario: Scenario, fleet: Fleet, controller: Controller,
                progress: Callable[[float, str], None] | None = None) -> Trajectory:
    """Fly until duration_s, or SETTLE_HOLD_S after every active vehicle is within tolerance.

    One cycle per 1/rate_hz of vehicle time: read state, controller step (timed), send, advance.
    A vehicle whose telemetry is non-finite/unhealthy is not followed; after LOST_AFTER_S of that
    it is removed from the formation (controller.remove_vehicle), recorded as a "dropped" event
    (the link reports its own "lost" event on heartbeat loss). A vehicle that still talks but
    cannot stay in the formation (FleetWatch: lost control, sensors failing, astray, battery low;
    see mission.config.types.FailsafeSpec) is removed the same way and retired: the fleet
    lands it and never commands it again.
    """
    period = 1.0 / scenario.rate_hz
    goals = np.asarray(scenario.goals, dtype=float)
    n = fleet.n
    active = np.ones(n, dtype=bool)
    watch = FleetWatch(scenario, n)
    ts, pos, vel, tilt, act, ref, step_ms, events = [], [], [], [], [], [], [], []
    segments: list[FormationSegment] = []
    has_ref = hasattr(controller, "ref_pos")
    fence = SetpointFence.from_scenario(scenario)   # None without a geofence: nothing is clamped
    guard = SeparationGuard(scenario.failsafe.separation_guard_m)
    state = sanitize(fleet.state())
    t0 = state.t
    settled_since = None
    next_progress = 1.0
    k = 0
    while True:
        t = state.t - t0
        for i, why, commandable in watch.leaving(state, active, t):
            controller.remove_vehicle(i)
            events.append({"t": float(t), "vehicle": i, "event": "dropped", "detail": why})
            if commandable:
                fleet.retire(i, why)
            active[i] = False
        if hasattr(controller, "goals"):
            goals = np.asarray(controller.goals, dtype=float)
        if not segments or not (np.array_equal(goals, segments[-1].goals)
                                and np.array_equal(controller.edges, segments[-1].edges)
                                and np.array_equal(controller.desired, segments[-1].desired)):
            segments.append(FormationSegment(t_s=float(t), goals=goals.copy(),
                                             edges=np.array(controller.edges, dtype=int).reshape(-1, 2),
                                             desired=np.array(controller.desired, dtype=float).reshape(-1)))
        rel = dataclasses.replace(state, t=t)
        c0 = time.perf_counter()
        sp = controller.step(t, rel)
        if fence is not None:   # no setpoint leaves the fence; the first clamp per vehicle is an event
            sp = fence.apply(sp, t, events, vel_meas=rel.vel)
        # last: measured vehicles too close are braked apart whatever the reference (or fence) says
        sp = guard.apply(rel, sp, active & rel.healthy, t, events)
        step_ms.append((time.perf_counter() - c0) * 1e3)
        fleet.send(sp)
        ts.append(t)
        pos.append(np.array(state.pos, dtype=float))
        vel.append(np.array(state.vel, dtype=float))
        tilt.append(np.array(state.tilt, dtype=float))
        act.append(active.copy())
        if has_ref:
            ref.append(np.array(controller.ref_pos, dtype=float))
        err = np.linalg.norm(state.pos - goals, axis=1)
        inside = bool(np.all(err[active] <= scenario.goal_tolerance_m)) if active.any() else True
        settled_since = (settled_since if settled_since is not None else t) if inside else None
        if progress is not None and t >= next_progress:
            progress(t, f"t={t:6.1f}s  max goal distance {np.nanmax(err[active]) if active.any() else 0.0:7.2f} m")
            next_progress += 1.0
        if t >= scenario.duration_s - 1e-9 or (settled_since is not None and t - settled_since >= SETTLE_HOLD_S):
            break
        k += 1
        state = sanitize(fleet.advance_to(t0 + k * period))
        # a fleet that had to jump ahead (the coordinator lagged its vehicles) skips the missed ticks
        k = max(k, int(np.floor((state.t - t0) / period + 1e-6)))
    return Trajectory(t=np.array(ts), pos=np.array(pos), vel=np.array(vel), tilt=np.array(tilt),
                      active=np.array(act), ref_pos=np.array(ref) if has_ref else None,
                      step_ms=np.array(step_ms), events=tuple(events), segments=tuple(segments))

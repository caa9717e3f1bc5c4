"""Flying the stored mission (PX4 AUTO.MISSION, ArduCopter AUTO) with the autopilot's own
machinery: takeoff, the moving target, the landing descent and the RTL legs (autopilot.py).

Per vehicle and event-driven: `tick` runs only for the vehicles in Mode.MISSION; the two arrays
the autopilot's vectorised step reads (`landing`, `returning`) are all it costs the others.
Items: NAV_TAKEOFF, NAV_WAYPOINT (param1 hold, acceptance radius param2 on PX4 or the
NAV_ACC_RAD / WPNAV_RADIUS parameter), NAV_LOITER_TIME, NAV_LAND, NAV_RETURN_TO_LAUNCH,
NAV_DELAY (param1 seconds; MAVSDK's hold) and DO_CHANGE_SPEED. A vehicle on the ground climbs to a first waypoint's altitude before it goes.
"""
from __future__ import annotations

import math
from enum import IntEnum

import numpy as np
from pymavlink.dialects.v20 import common as mav

from sim_vehicle.mission import ACTIVE, COMPLETE, NOT_STARTED, MissionItem
from sim_vehicle.personas import Mode, SetpointError

# ArduCopter's "Mission: N NAME" texts (AP_Mission command names)
_AP_NAMES = {mav.MAV_CMD_NAV_WAYPOINT: "WP", mav.MAV_CMD_NAV_TAKEOFF: "Takeoff", mav.MAV_CMD_NAV_LAND: "Land",
             mav.MAV_CMD_NAV_LOITER_TIME: "LoitTime", mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: "RTL",
             mav.MAV_CMD_DO_CHANGE_SPEED: "ChangeSpeed", mav.MAV_CMD_NAV_DELAY: "Delay"}
_ALT_REF = {mav.MAV_FRAME_GLOBAL: "amsl", mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: "home",
            mav.MAV_FRAME_GLOBAL_TERRAIN_ALT: "terrain"}


class Phase(IntEnum):
    IDLE = 0      # not flying an item (on the ground waiting, or the mission is over)
    CLIMB = 1     # takeoff (a NAV_TAKEOFF, or the climb before a first waypoint)
    GO = 2        # towards a waypoint / loiter / land position
    HOLD = 3      # waiting there (param1)
    LAND = 4      # the landing descent (a NAV_LAND, or the end of an RTL)
    RTL = 5       # ArduCopter's RTL legs inside AUTO
    LANDED = 6    # touched down, waiting for the auto-disarm


class MissionFlight:
    """The mission flight of an Autopilot's n vehicles."""

    def __init__(self, ap):
        n = ap.n
        self.ap = ap
        self.phase = np.zeros(n, int)
        self.landing = np.zeros(n, bool)     # tick: landing descent rates, disarm as LAND does
        self.returning = np.zeros(n, bool)   # tick: the RTL legs
        self.started = np.zeros(n, bool)     # ArduCopter: MAV_CMD_MISSION_START given (auto_armed)
        self.complete = np.zeros(n, bool)
        self.hold_until = np.zeros(n)
        self.speed = np.full(n, math.nan)    # DO_CHANGE_SPEED (NaN: the persona's cruise speed)
        self.item: list[MissionItem | None] = [None] * n   # the item being flown (ArduPilot keeps it across uploads)

    # ----------------------------------------------------------- queries --
    def status(self, i: int) -> int:
        """MISSION_CURRENT.mission_state (ArduPilot's mission state)."""
        if self.complete[i]:
            return COMPLETE
        return ACTIVE if self.ap.mode[i] == Mode.MISSION else NOT_STARTED

    def refusal(self, i: int) -> str | None:
        """Why vehicle i cannot enter Mode.MISSION now (None: it can)."""
        missions = self.ap.missions
        items = missions.mission(i)[missions.first_seq():]
        if not items:
            return "Mission denied: no valid mission"
        if missions.rules.start_needs_command and self.ap.armed[i] and self.ap.landed[i]:
            first = missions.mission(i)[min(max(missions.current[i], missions.first_seq()), len(missions.mission(i)) - 1)]
            if first.command != mav.MAV_CMD_NAV_TAKEOFF:
                return "Auto: Missing Takeoff Cmd"
        return None

    # ------------------------------------------------------------ events --
    def enter(self, i: int) -> None:
        """Vehicle i entered Mode.MISSION (or was armed in it)."""
        self.leave(i)
        if not self.ap.armed[i]:
            self.started[i] = False
        if self.complete[i]:
            # a finished mission starts over (AP_Mission::resume); PX4 re-enters where it stopped
            self.complete[i] = False
            if self.ap.missions.rules.home_item:
                self.ap.missions.set_current(i, 1)
        self._begin(i)

    def leave(self, i: int) -> None:
        self.phase[i] = Phase.IDLE
        self.landing[i] = self.returning[i] = False

    def start(self, i: int) -> None:
        """MAV_CMD_MISSION_START, vehicle i in Mode.MISSION: ArduCopter starts now (restarting a
        finished mission)."""
        self.started[i] = True
        self.enter(i)

    def changed(self, i: int, what: str) -> None:
        """The stored mission or the current item changed (mission.Missions)."""
        ap = self.ap
        if what == "current":
            self.complete[i] = False
        if ap.mode[i] != Mode.MISSION or not ap.armed[i] or (ap.landed[i] and self.phase[i] == Phase.IDLE):
            return
        if what == "current" or not ap.missions.rules.home_item:
            # PX4 flies a new mission from its current item at once; ArduCopter finishes the item
            # it is flying (held in memory) and goes on with the new list
            self.complete[i] = False
            self._begin(i)

    # ------------------------------------------------------------- items --
    def _begin(self, i: int) -> None:
        """Fly the current item (or end the mission when there is none)."""
        ap, missions = self.ap, self.ap.missions
        if ap.mode[i] != Mode.MISSION or not ap.armed[i]:
            return
        if ap.landed[i] and missions.rules.start_needs_command and not self.started[i]:
            return      # ArduCopter AUTO on the ground waits for MISSION_START (no throttle here)
        items, seq = missions.mission(i), int(missions.current[i])
        seq = max(seq, missions.first_seq())
        if seq >= len(items):
            self._finish(i)
            return
        missions.set_current(i, seq)
        item = self.item[i] = items[seq]
        if missions.rules.home_item:
            ap.text(i, f"Mission: {seq} {_AP_NAMES.get(item.command, item.command)}", mav.MAV_SEVERITY_INFO)
        self.landing[i] = self.returning[i] = False
        cmd = item.command
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            if item.params[1] > 0:
                self.speed[i] = item.params[1]
            self._advance(i)
            return
        if cmd == mav.MAV_CMD_NAV_DELAY:
            self.phase[i] = Phase.HOLD       # where it is, for param1 seconds
            self.hold_until[i] = ap.t + max(item.params[0], 0.0)
            return
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if missions.rules.rtl_item_mode:
                ap.set_mode(i, Mode.RTL)      # PX4's navigator hands a mission RTL to AUTO.RTL
            else:
                self.phase[i] = Phase.RTL
                self.returning[i] = True
                ap.start_return(i)
            return
        try:
            target = self._target(i, item)
        except SetpointError as e:
            ap.text(i, f"Mission item {seq}: {e}")
            self._advance(i)
            return
        if cmd == mav.MAV_CMD_NAV_TAKEOFF or ap.landed[i]:
            if cmd == mav.MAV_CMD_NAV_LAND:
                self._land(i)
                return
            ap.tgt[i, :2] = ap.goal[i, :2] = ap.fleet.pos[i, :2]
            ap.start_takeoff(i, -target[2])
            self.phase[i] = Phase.CLIMB
            return
        self._go(i, target)

    def _target(self, i: int, item: MissionItem) -> np.ndarray:
        """Local NED of an item; lat/lon 0/0 (a land or takeoff "here") keeps the vehicle's xy."""
        ap = self.ap
        pos = ap.fleet.pos[i]
        if item.command == mav.MAV_CMD_NAV_LAND:
            alt_ref, z = "amsl", 0.0
        else:
            alt_ref, z = _ALT_REF[item.frame], item.z
        if item.x == 0 and item.y == 0:
            ned = ap.local_of_global(i, 0.0, 0.0, z, alt_ref)
            ned[:2] = pos[:2]
        else:
            ned = ap.local_of_global(i, item.x * 1e-7, item.y * 1e-7, z, alt_ref)
        if item.command == mav.MAV_CMD_NAV_LAND:
            ned[2] = ap.tgt[i, 2]          # go there at the altitude it has, then descend
        return ned

    def _go(self, i: int, target: np.ndarray) -> None:
        ap = self.ap
        ap.goal[i] = target
        ap.speed[i] = 0.0            # tick ramps it up and down (a leg starts and ends at rest)
        yaw = self.item[i].params[3]
        # PX4 turns to a waypoint's param4 heading; ArduCopter stores none (param4 comes back 0)
        if self.item[i].command == mav.MAV_CMD_NAV_WAYPOINT and math.isfinite(yaw) and not ap.missions.rules.home_item:
            ap.hold_yaw[i] = math.radians(yaw)
        self.phase[i] = Phase.GO

    def _land(self, i: int) -> None:
        self.phase[i] = Phase.LAND
        self.landing[i] = True
        self.ap.start_descent(i)

    def land_after_return(self, i: int) -> None:
        """ArduCopter's RTL item is over home: land."""
        self.returning[i] = False
        self._land(i)

    def _reached(self, i: int, seq: int) -> None:
        self.ap.send(i, mav.MAVLink_mission_item_reached_message(seq))
        if self.ap.missions.rules.home_item and self.item[i].command == mav.MAV_CMD_NAV_WAYPOINT:
            self.ap.text(i, f"Reached command #{seq}", mav.MAV_SEVERITY_INFO)

    def _advance(self, i: int) -> None:
        self.ap.missions.set_current(i, int(self.ap.missions.current[i]) + 1)
        self._begin(i)

    def _finish(self, i: int) -> None:
        ap = self.ap
        self.complete[i] = True
        self.phase[i] = Phase.IDLE
        end = ap.missions.rules.end_mode
        if end is not None and not ap.landed[i]:
            goal = ap.goal[i].copy()
            ap.set_mode(i, end)                     # PX4: AUTO.LOITER where the last item left it
            ap.tgt[i] = ap.goal[i] = goal

    # ------------------------------------------------------------- timer --
    def tick(self, rows: np.ndarray, arrived: np.ndarray, dt: float) -> None:
        """Vehicles `rows` are in Mode.MISSION; `arrived`: (n,) moving target at its goal."""
        ap = self.ap
        missions = ap.missions
        radius, alt_radius = ap.si("wp_radius"), ap.si("wp_alt_radius")
        cruise, accel = ap.si("cruise_speed"), ap.si("wp_accel")
        for i in rows.tolist():
            phase = self.phase[i]
            if not ap.armed[i]:
                if phase != Phase.IDLE:     # landed and disarmed (or disarmed) mid-mission
                    self.leave(i)
                    if missions.rules.home_item:
                        missions.set_current(i, 1)     # ArduCopter rewinds to its first item
                        ap.text(i, "Mission: 1", mav.MAV_SEVERITY_INFO)
                    else:
                        self.complete[i] = True
                continue
            seq = int(missions.current[i])
            if phase == Phase.CLIMB and not ap.taking_off[i]:
                if self.item[i].command == mav.MAV_CMD_NAV_TAKEOFF:
                    self._reached(i, seq)
                    self._advance(i)
                else:
                    self._go(i, self._target(i, self.item[i]))
            elif phase == Phase.GO and not arrived[i]:
                # the leg's target accelerates and brakes at the persona's auto-mode acceleration
                # (MPC_ACC_HOR / WPNAV_ACCEL) rather than stepping to cruise speed and back
                top = self.speed[i] if math.isfinite(self.speed[i]) else cruise[i]
                left = float(np.linalg.norm(ap.goal[i] - ap.tgt[i]))
                ap.speed[i] = max(min(top, ap.speed[i] + accel[i] * dt, math.sqrt(2.0 * accel[i] * left)), 0.1)
            elif phase == Phase.GO:
                item = self.item[i]
                off = ap.fleet.pos[i] - ap.goal[i]
                r = item.params[1] if (item.command == mav.MAV_CMD_NAV_WAYPOINT and item.params[1] > 0) else radius[i]
                if math.hypot(off[0], off[1]) > r or abs(off[2]) > alt_radius[i]:
                    continue
                if item.command == mav.MAV_CMD_NAV_LAND:
                    self._land(i)
                    continue
                self.phase[i] = Phase.HOLD
                self.hold_until[i] = ap.t + max(item.params[0], 0.0)
            elif phase == Phase.LAND and ap.landed[i]:
                self.phase[i] = Phase.LANDED
                if missions.rules.reached_land and self.item[i].command == mav.MAV_CMD_NAV_LAND:
                    self._reached(i, seq)      # PX4 reports a land item at touchdown
            if self.phase[i] == Phase.HOLD and ap.t >= self.hold_until[i]:
                self._reached(i, seq)
                self._advance(i)

"""The mission protocol of the simulated autopilot: each vehicle's stored mission, fence and rally
lists, and the transfers that upload, download, clear them and set the current item
(MISSION_COUNT, MISSION_REQUEST_LIST, MISSION_REQUEST(_INT), MISSION_ITEM(_INT), MISSION_ACK,
MISSION_CLEAR_ALL, MISSION_SET_CURRENT, MISSION_CURRENT), answered as the persona's autopilot
does (personas.MissionRules, Persona.mission_item).

Event-driven and per vehicle: nothing runs per tick unless a transfer is open (`tick` re-requests
an item the ground station has not sent and gives a silent transfer up). Fence and rally lists are
stored and sent back as uploaded; they change no behaviour (the geofence is the parameters').
Refused or malformed mission messages are answered as the real autopilot does and counted.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

from sim_vehicle.personas import MissionItemError, Persona

MISSION, FENCE, RALLY = mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY
STORED_TYPES = (MISSION, FENCE, RALLY)
GLOBAL_FRAMES = frozenset({mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                           mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                           mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
_TO_INT_FRAME = {mav.MAV_FRAME_GLOBAL: mav.MAV_FRAME_GLOBAL_INT,
                 mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                 mav.MAV_FRAME_GLOBAL_TERRAIN_ALT: mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
MESSAGES = frozenset({"MISSION_COUNT", "MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT",
                      "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT"})
# MISSION_CURRENT.mission_state (ArduPilot fills it in)
NO_MISSION, NOT_STARTED, ACTIVE, COMPLETE = (mav.MISSION_STATE_NO_MISSION, mav.MISSION_STATE_NOT_STARTED,
                                             mav.MISSION_STATE_ACTIVE, mav.MISSION_STATE_COMPLETE)


@dataclass(frozen=True)
class MissionItem:
    """A stored item: frame without _INT, x/y degE7 in global frames (raw otherwise), SI z."""
    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    autocontinue: int = 1


@dataclass
class Transfer:
    """An open upload or (PX4) download with one ground station."""
    upload: bool
    mission_type: int
    partner: tuple[int, int]
    count: int
    last_rx: float
    seq: int = 0                  # next item expected (upload) / request expected (PX4 download)
    items: list[MissionItem] = field(default_factory=list)
    current: int = -1             # the uploaded item marked current (PX4 starts there)
    last_tx: float = -math.inf


class Missions:
    """Mission lists and transfers of n vehicles. `send(i, msg)`, `text(i, text)` reach vehicle i's
    link; `status(i)` is its flight's MISSION_STATE; `changed(i, what)` tells the flight that the
    mission ("mission") or the current item ("current") changed."""

    def __init__(self, persona: Persona, n: int, send: Callable, text: Callable, home_lla: np.ndarray,
                 status: Callable[[int], int], changed: Callable[[int, str], None]):
        self.persona, self.rules = persona, persona.mission
        self.send, self.text, self.home_lla, self.status, self.changed = send, text, home_lla, status, changed
        home = [self._home_item(i) for i in range(n)] if self.rules.home_item else [None] * n
        self.lists = [{MISSION: [] if h is None else [h], FENCE: [], RALLY: []} for h in home]
        self.current = np.zeros(n, int)
        self.transfers: dict[int, Transfer] = {}
        # PX4 requests in the flavour the ground station last used, MISSION_REQUEST after a boot
        self.int_mode = np.zeros(n, bool)
        self.last_upload: dict[int, tuple[tuple[int, int], int]] = {}   # PX4: partner, count of the last upload
        self.refused = np.zeros(n, int)
        self.t = 0.0

    # ------------------------------------------------------------ queries --
    def mission(self, i: int) -> list[MissionItem]:
        return self.lists[i][MISSION]

    def first_seq(self) -> int:
        return 1 if self.rules.home_item else 0

    def _home_item(self, i: int) -> MissionItem:
        lat, lon, alt = self.home_lla[i]
        return MissionItem(mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL, (0.0,) * 4,
                           int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt))

    def current_message(self, i: int):
        count = len(self.mission(i))
        total = max(count - self.rules.total_offset, 0) if self.rules.total_offset else (count or 65535)
        state = (NO_MISSION if count <= self.first_seq() else self.status(i)) if self.rules.reports_state else 0
        return mav.MAVLink_mission_current_message(int(self.current[i]), total, state, 0)

    def set_current(self, i: int, seq: int) -> None:
        if seq != self.current[i]:
            self.current[i] = seq
            self.send(i, self.current_message(i))

    def valid_current(self, i: int, seq) -> bool:
        return isinstance(seq, (int, float)) and math.isfinite(seq) and self.first_seq() <= seq < len(self.mission(i))

    # ------------------------------------------------------------ replies --
    def _ack(self, i: int, partner: tuple[int, int], result: int, mission_type: int) -> None:
        if result != mav.MAV_MISSION_ACCEPTED:
            self.refused[i] += 1
        self.send(i, mav.MAVLink_mission_ack_message(*partner, result, mission_type))

    def _refuse(self, i: int, text: str) -> None:
        """Dropped without an answer (as the real one), with its STATUSTEXT."""
        self.refused[i] += 1
        self.text(i, text)

    def _unsupported_type(self) -> int:
        return mav.MAV_MISSION_UNSUPPORTED if self.rules.other_types_answer == "unsupported" else mav.MAV_MISSION_INVALID

    def _request(self, i: int, tr: Transfer) -> None:
        legacy = self.rules.legacy_requests_up or not self.int_mode[i]
        cls = mav.MAVLink_mission_request_message if legacy else mav.MAVLink_mission_request_int_message
        self.send(i, cls(*tr.partner, tr.seq, tr.mission_type))
        tr.last_tx = self.t

    def _item_message(self, i: int, m_type: int, seq: int, partner: tuple[int, int], as_int: bool):
        items = self.lists[i][m_type]
        item = self._home_item(i) if m_type == MISSION and seq == 0 and self.rules.home_item else items[seq]
        current = int(m_type == MISSION and seq == self.current[i]
                      and (not self.rules.reports_state or self.status(i) == ACTIVE))
        frame = _TO_INT_FRAME.get(item.frame, item.frame) if as_int and self.rules.int_frames_down else item.frame
        scale = item.frame in GLOBAL_FRAMES
        head = (*partner, seq, frame, item.command, current, item.autocontinue, *item.params)
        if as_int:
            return mav.MAVLink_mission_item_int_message(*head, item.x, item.y, item.z, m_type)
        return mav.MAVLink_mission_item_message(*head, item.x * (1e-7 if scale else 1.0),
                                                item.y * (1e-7 if scale else 1.0), item.z, m_type)

    # ------------------------------------------------------------ input ----
    def handle(self, i: int, m, trusted: bool) -> None:
        """A MESSAGES message for vehicle i; `trusted`: from its controlling ground station (only
        that one may change the mission)."""
        kind = m.get_type()
        partner = (m.get_srcSystem(), m.get_srcComponent())
        if kind in ("MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
                    "MISSION_SET_CURRENT") and not trusted:
            self._refuse(i, f"{kind} from sysid {partner[0]} ignored")
            return
        tr = self.transfers.get(i)
        if tr is not None and tr.partner == partner:
            tr.last_rx = self.t
        if kind == "MISSION_COUNT":
            self._on_count(i, m, partner, tr)
        elif kind in ("MISSION_ITEM", "MISSION_ITEM_INT"):
            self._on_item(i, m, partner, tr, kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_REQUEST_LIST":
            self._on_request_list(i, m, partner, tr)
        elif kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            self._on_request(i, m, partner, tr, kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_ACK":
            if tr is None or tr.partner != partner or not self.rules.download_state:
                return
            if tr.upload and m.type == mav.MAV_MISSION_UNSUPPORTED:
                # PX4: the ground station wants the other request flavour (MAVSDK NACKs
                # MISSION_REQUEST, which PX4 sends after a boot)
                self.int_mode[i] = not self.int_mode[i]
                self._request(i, tr)
            elif not tr.upload or m.type == mav.MAV_MISSION_OPERATION_CANCELLED:
                del self.transfers[i]    # PX4 ends a download on the ACK, an upload it cancels
        elif kind == "MISSION_CLEAR_ALL":
            self._on_clear(i, m.mission_type, partner, tr)
        else:
            self._on_set_current(i, m.seq, tr)

    def _on_count(self, i, m, partner, tr):
        m_type, count = m.mission_type, m.count
        if tr is not None:
            if tr.upload and tr.partner == partner and not self.rules.download_state:
                pass      # ArduPilot: the same ground station restarts its upload
            elif tr.upload and tr.partner == partner and tr.seq == 0:
                self._request(i, tr)   # PX4: our first MISSION_REQUEST was lost
                return
            else:
                if self.rules.download_state:
                    self.text(i, "WPM: IGN MISSION_COUNT: Busy")
                    self._ack(i, partner, mav.MAV_MISSION_ERROR, m_type)
                else:   # ArduPilot: another ground station is uploading
                    self._ack(i, partner, mav.MAV_MISSION_DENIED, m_type)
                return
        if m_type not in STORED_TYPES:
            self._ack(i, partner, self._unsupported_type(), m_type)
            return
        if count > self.rules.max_items:
            self.text(i, f"Only {self.rules.max_items} items are supported")
            self._ack(i, partner, mav.MAV_MISSION_NO_SPACE, m_type)
            return
        self.transfers.pop(i, None)
        if not self.rules.failed_upload_keeps_old:
            del self.lists[i][m_type][count:]   # ArduPilot writes the upload over the stored list
        if count == 0:
            self._store(i, m_type, [], -1)
            self._ack(i, partner, mav.MAV_MISSION_ACCEPTED, m_type)
            return
        tr = self.transfers[i] = Transfer(True, m_type, partner, count, self.t)
        self._request(i, tr)

    def _on_item(self, i, m, partner, tr, is_int):
        if tr is None or not tr.upload:
            last = self.last_upload.get(i)
            if tr is None and self.rules.download_state and last == (partner, m.seq + 1):
                self._ack(i, partner, mav.MAV_MISSION_ACCEPTED, m.mission_type)   # PX4: our last ACK was lost
            else:
                self.text(i, "IGN MISSION_ITEM: No transfer")
                self._ack(i, partner, mav.MAV_MISSION_ERROR, m.mission_type)
            return
        if partner != tr.partner:
            if self.rules.wrong_seq_ack:
                self._ack(i, partner, mav.MAV_MISSION_DENIED, m.mission_type)
            else:
                self._refuse(i, "REJ. MIS ITEM: partner id mismatch")
            return
        if m.mission_type != tr.mission_type:
            self._ack(i, partner, mav.MAV_MISSION_ERROR, m.mission_type)
            return
        if m.seq != tr.seq:
            if self.rules.wrong_seq_ack:
                self._ack(i, partner, mav.MAV_MISSION_INVALID_SEQUENCE, tr.mission_type)
            else:
                self.refused[i] += 1     # PX4 drops it and re-requests on its timer
            return
        self.int_mode[i] = is_int
        try:
            item = self._parse(m, is_int, tr.mission_type)
        except MissionItemError as e:
            del self.transfers[i]
            self.text(i, f"Mission item {m.seq} rejected: {e}")
            self._ack(i, partner, e.result, tr.mission_type)
            if not self.rules.failed_upload_keeps_old:
                self.changed(i, "mission")
            return
        if self.rules.failed_upload_keeps_old:
            tr.items.append(item)
        else:
            stored = self.lists[i][tr.mission_type]
            stored[m.seq:m.seq + 1] = [item]
        if m.current == 1:
            tr.current = m.seq
        tr.seq += 1
        if tr.seq < tr.count:
            self._request(i, tr)
            return
        del self.transfers[i]
        self.last_upload[i] = (partner, tr.count)
        self._store(i, tr.mission_type, tr.items, tr.current)
        if self.rules.home_item:
            self.text(i, "Flight plan received", mav.MAV_SEVERITY_INFO)
        self._ack(i, partner, mav.MAV_MISSION_ACCEPTED, tr.mission_type)

    def _parse(self, m, is_int: bool, m_type: int) -> MissionItem:
        values = (m.param1, m.param2, m.param3, m.param4, m.z)
        if not all(isinstance(v, (int, float)) and not math.isinf(v) for v in values):
            raise MissionItemError(mav.MAV_MISSION_ERROR, "parameter not finite")
        if m.frame in GLOBAL_FRAMES:
            x, y = (m.x, m.y) if is_int else (round(m.x * 1e7), round(m.y * 1e7))
            if not (abs(x) <= 900_000_000 and abs(y) <= 1_800_000_000):
                raise MissionItemError(mav.MAV_MISSION_INVALID_PARAM5_X, "latitude/longitude out of range")
        else:
            x, y = (m.x, m.y) if is_int else (round(m.x), round(m.y)) if math.isfinite(m.x + m.y) else (0, 0)
        params = (m.param1, m.param2, m.param3, m.param4)
        if m_type != MISSION:
            return MissionItem(m.command, m.frame, params, x, y, m.z, m.autocontinue)
        frame, params, x, y, z = self.persona.mission_item(m.command, m.frame, params, x, y, m.z)
        return MissionItem(m.command, frame, tuple(float(p) for p in params), x, y, float(z), m.autocontinue)

    def _store(self, i: int, m_type: int, items: list[MissionItem], current: int) -> None:
        """An upload completed (PX4: the new list replaces the old one whole)."""
        if self.rules.failed_upload_keeps_old:
            self.lists[i][m_type] = list(items)
        if m_type != MISSION:
            return
        if not self.rules.home_item:
            self.current[i] = max(current, 0)     # PX4 starts a new mission at the item marked current
            self.send(i, self.current_message(i))
        self.changed(i, "mission")

    def _on_request_list(self, i, m, partner, tr):
        m_type = m.mission_type
        if m_type not in STORED_TYPES:
            if self.rules.other_types_answer == "count0":
                self.send(i, mav.MAVLink_mission_count_message(*partner, 0, m_type))
            else:
                self._ack(i, partner, mav.MAV_MISSION_UNSUPPORTED, m_type)
            return
        if tr is not None and tr.upload:
            if self.rules.download_state:
                self._refuse(i, "Mission download request ignored, already active")
            else:
                self._ack(i, partner, mav.MAV_MISSION_DENIED, m_type)
            return
        count = len(self.lists[i][m_type])
        if self.rules.download_state:
            self.transfers[i] = Transfer(False, m_type, partner, count, self.t)
        self.send(i, mav.MAVLink_mission_count_message(*partner, count, m_type))

    def _on_request(self, i, m, partner, tr, is_int):
        m_type, seq = m.mission_type, m.seq
        if self.rules.download_state:
            # mavlink_mission.cpp handle_mission_request_both: in order (or the last one again)
            self.int_mode[i] = is_int
            if tr is None:
                self.refused[i] += 1   # "silently ignored as some OSDs have buggy implementations"
                return
            if tr.partner != partner or tr.upload:
                self._refuse(i, "WPM: REJ. CMD: Busy" if tr.upload else "WPM: REJ. CMD: partner id mismatch")
                return
            if m_type != tr.mission_type:
                self.refused[i] += 1
                return
            if seq == tr.seq and seq < tr.count:
                tr.seq += 1
            elif seq != tr.seq - 1:
                del self.transfers[i]
                self.text(i, "WPM: REJ. CMD: Req. WP was unexpected")
                self._ack(i, partner, mav.MAV_MISSION_ERROR, m_type)
                return
        else:
            if tr is not None:
                self._ack(i, partner, mav.MAV_MISSION_DENIED, m_type)
                return
            if m_type not in STORED_TYPES:
                self._ack(i, partner, mav.MAV_MISSION_UNSUPPORTED, m_type)
                return
            count = len(self.lists[i][m_type])
            if seq >= count and not (m_type == MISSION and seq == 0 and self.rules.home_item):
                # ArduPilot tells the ground station the real size first
                self.send(i, mav.MAVLink_mission_count_message(*partner, count, m_type))
                self._ack(i, partner, mav.MAV_MISSION_INVALID_SEQUENCE, m_type)
                return
        self.send(i, self._item_message(i, m_type, seq, partner, is_int))

    def _on_clear(self, i, m_type, partner, tr):
        if tr is not None:
            if self.rules.download_state:
                self._refuse(i, "WPM: IGN CLEAR CMD: Busy")
            else:
                self._ack(i, partner, mav.MAV_MISSION_ERROR, m_type)
            return
        if m_type not in STORED_TYPES and (self.rules.other_types_answer == "unsupported"):
            self._ack(i, partner, mav.MAV_MISSION_UNSUPPORTED, m_type)
            return
        if m_type in (MISSION, mav.MAV_MISSION_TYPE_ALL) and self.rules.clear_running_refused \
                and self.status(i) == ACTIVE:
            self._ack(i, partner, mav.MAV_MISSION_ERROR, m_type)    # AP_Mission::clear while running
            return
        # PX4 answers ACCEPTED to a type it does not know too (mavlink_mission.cpp handle_mission_clear_all)
        for t in (STORED_TYPES if m_type == mav.MAV_MISSION_TYPE_ALL else (m_type,)):
            if t in STORED_TYPES:
                self.lists[i][t] = []
                if t == MISSION:
                    self.set_current(i, 0)
                    self.changed(i, "mission")
        self._ack(i, partner, mav.MAV_MISSION_ACCEPTED, m_type)

    def _on_set_current(self, i, seq, tr):
        if tr is not None and self.rules.download_state:
            self._refuse(i, "WPM: IGN WP CURR CMD: Busy")
        elif not self.valid_current(i, seq):
            self._refuse(i, "WPM: WP CURR CMD: Not in list")
        else:
            self.set_current(i, int(seq))
            self.changed(i, "current")

    # ------------------------------------------------------------ timers ---
    def tick(self, t: float) -> None:
        """Re-request and time out open transfers (only called while there are any)."""
        self.t = t
        for i, tr in list(self.transfers.items()):
            if t - tr.last_rx > self.rules.timeout_s:
                del self.transfers[i]
                if tr.upload and self.rules.timeout_ack:
                    self.text(i, "Mission upload timeout")
                    self._ack(i, tr.partner, mav.MAV_MISSION_OPERATION_CANCELLED, tr.mission_type)
                else:
                    self._refuse(i, "Operation timeout")
                if tr.upload and not self.rules.failed_upload_keeps_old:
                    self.changed(i, "mission")
            elif tr.upload and t - tr.last_tx > self.rules.resend_s:
                self._request(i, tr)

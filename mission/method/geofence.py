"""The geofence on the coordinator's side: setpoints are clamped into it before they are sent.

A fence (mission.config.types.GeofenceSpec) is a ceiling (max altitude above home, ENU z), a disc (max
horizontal distance from home, the ENU origin) and optionally an inclusion polygon in ENU (x, y).
The coordinator keeps its setpoints ``margin_m`` inside all three, so a vehicle that lags or
overshoots its setpoint a little still stays inside the fence the vehicle itself enforces.

Everything is vectorised over the (N, 3) rows of a fleet's setpoints; a row of NaN (a vehicle
not commanded) passes through untouched. A clamped setpoint also loses the outward part of its
velocity / acceleration feed-forward (an outward feed-forward would carry the vehicle past the
clamped position). Given the vehicles' measured velocities, a vehicle heading for the boundary
gets its braking distance added to the margin, so it starts braking in time (a reference that
climbs at full speed into a ceiling would otherwise carry the vehicle ~1-2 m through it).

The vehicles' own fences (PX4 GF_*, ArduPilot FENCE_*) are circles about each vehicle's home and a
ceiling above it: ``onboard_limits`` gives those per vehicle so that they contain the scenario's
fence (the vehicle's fence is the backstop for a coordinator gone wrong, and must not fire while
the coordinator obeys the fence; the polygon is the coordinator's alone).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mission.config.types import GeofenceSpec, Scenario

FENCE_MARGIN_M = 1.0       # setpoints stay this far inside the fence ...
BRAKE_MPS2 = 2.0           # ... plus the stopping distance v * REACT_S + v^2 / (2 BRAKE_MPS2) of
REACT_S = 0.3              # a vehicle's measured speed v towards the boundary (it cannot stop on
                           # the spot, and a loaded ground station's setpoints come late)
_POLY_ITERATIONS = 6       # alternating projections (disc <-> polygon; concave corners)
_EPS = 1e-9


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def points_in_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool: inside the polygon (even-odd rule; points on an edge may go either way)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    a, b = poly, np.roll(poly, -1, axis=0)                       # (K, 2) edges a -> b
    px, py = xy[:, 0:1], xy[:, 1:2]                              # (N, 1)
    straddle = (a[:, 1] > py) != (b[:, 1] > py)                  # (N, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.count_nonzero(straddle & (px < x_cross), axis=1) % 2) == 1


def nearest_on_boundary(xy: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: the nearest boundary point (N, 2), its distance (N,), and the inward unit normal
    of the edge it lies on (N, 2)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a                                                    # (K, 2)
    len2 = np.maximum(np.sum(ab * ab, axis=1), _EPS)
    t = np.clip(np.einsum("nkd,kd->nk", xy[:, None, :] - a[None], ab) / len2, 0.0, 1.0)   # (N, K)
    q = a[None] + t[..., None] * ab[None]                         # (N, K, 2)
    d = np.linalg.norm(xy[:, None, :] - q, axis=2)
    k = np.argmin(d, axis=1)
    rows = np.arange(len(xy))
    ccw = _signed_area(poly) > 0
    inward = np.stack([-ab[:, 1], ab[:, 0]], axis=1) * (1.0 if ccw else -1.0)
    inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), _EPS)
    return q[rows, k], d[rows, k], inward[k]


def fence_items(scenario: Scenario, slot_alt_m: float = 0.0) -> list[tuple[str, np.ndarray]]:
    """What a mission visits, as (name, ENU point): each start slot (raised by slot_alt_m: `fly`
    assembles above them), each goal, each obstacle's centre and the points of its path."""
    items = [(f"slot {i}", p + np.array([0.0, 0.0, slot_alt_m])) for i, p in enumerate(scenario.vehicles.spawn)]
    items += [(f"goal {i}", p) for i, p in enumerate(scenario.goals)]
    for k, ob in enumerate(scenario.obstacles):
        items += [(f"obstacles[{k}]", np.asarray(c, dtype=float))
                  for c in (ob.center, *(wp[1:] for wp in ob.waypoints))]
    return items


def beyond_bounds(fence: GeofenceSpec, point) -> str | None:
    """Why an ENU point is outside the fence's bounds about the origin - farther than max_distance
    horizontally or above max_altitude, enabled or not ("1200 m from the origin - beyond
    geofence.max_distance 1000 m") - or None."""
    x, y, z = (float(v) for v in point)
    dist = math.hypot(x, y)
    if not dist <= fence.max_distance_m:   # NaN too: a position never known is not inside
        return f"{dist:.0f} m from the origin - beyond geofence.max_distance {fence.max_distance_m:g} m"
    if not z <= fence.max_altitude_m:
        return f"{z:.0f} m above the origin - beyond geofence.max_altitude {fence.max_altitude_m:g} m"
    return None


@dataclass(frozen=True)
class Geofence:
    max_altitude_m: float = np.inf
    max_distance_m: float = np.inf
    polygon: np.ndarray | None = None        # (K, 2) ENU x, y; None = no polygon
    margin_m: float = FENCE_MARGIN_M
    action: str = "hold"

    @classmethod
    def from_spec(cls, spec: GeofenceSpec, margin_m: float = FENCE_MARGIN_M) -> "Geofence | None":
        """The fence of a scenario's geofence section; None when it is not enabled."""
        if not spec.enabled:
            return None
        poly = np.asarray(spec.polygon, dtype=float).reshape(-1, 2) if spec.polygon else None
        return cls(float(spec.max_altitude_m), float(spec.max_distance_m), poly, float(margin_m), spec.action)

    # ------------------------------------------------------------------ queries
    def contains(self, pts: np.ndarray, margin_m: float = 0.0, tol: float = 1e-6) -> np.ndarray:
        """(N,) bool: each point at least margin_m inside the fence (within tol). NaN rows: True."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 3)
        ok = ~np.all(np.isfinite(pts), axis=1)
        fin = ~ok
        p = pts[fin]
        inside = p[:, 2] <= self.max_altitude_m - margin_m + tol
        inside &= np.hypot(p[:, 0], p[:, 1]) <= self.max_distance_m - margin_m + tol
        if self.polygon is not None and len(p):
            in_poly = points_in_polygon(p[:, :2], self.polygon)
            _, dist, _ = nearest_on_boundary(p[:, :2], self.polygon)
            inside &= in_poly & (dist >= margin_m - tol) if margin_m > 0 else in_poly | (dist <= tol)
        ok[fin] = inside
        return ok

    # ------------------------------------------------------------------ clamping
    def _clamp_disc(self, xy: np.ndarray, margin: np.ndarray) -> np.ndarray:
        r_max = np.maximum(self.max_distance_m - margin, 0.0)
        r = np.hypot(xy[:, 0], xy[:, 1])
        scale = np.where(r > r_max, r_max / np.maximum(r, _EPS), 1.0)
        return xy * scale[:, None]

    def _clamp_polygon(self, xy: np.ndarray, margin: np.ndarray) -> np.ndarray:
        m = margin
        q, dist, normal = nearest_on_boundary(xy, self.polygon)
        inside = points_in_polygon(xy, self.polygon)
        bad = ~inside | (dist < m)
        if not bad.any():
            return xy
        out = xy.copy()
        p = xy[bad]
        q, dist, normal, inside, m = q[bad], dist[bad], normal[bad], inside[bad], m[bad][:, None]
        # move to margin m inside from the nearest boundary point: along (p - q) when p is inside,
        # (q - p) when outside, the edge's inward normal when p is on the boundary
        u = np.where(inside[:, None], p - q, q - p)
        norm = np.linalg.norm(u, axis=1, keepdims=True)
        u = np.where(norm > 1e-9, u / np.maximum(norm, _EPS), normal)
        out[bad] = q + m * u
        return out

    def _clamp_xy(self, xy: np.ndarray, margin: np.ndarray) -> np.ndarray:
        xy = self._clamp_disc(xy, margin)
        if self.polygon is not None:
            for _ in range(_POLY_ITERATIONS):
                xy = self._clamp_disc(self._clamp_polygon(xy, margin), margin)
                if self.contains(np.column_stack([xy, np.zeros(len(xy))]),
                                 margin_m=float(margin.min()), tol=1e-6).all():
                    break
        return xy

    def _margins(self, pos: np.ndarray, vel_meas: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(vertical, horizontal) margin per row: margin_m plus the braking distance of the
        measured speed towards the ceiling / away from home (NaN or no velocity: none)."""
        n = len(pos)
        base = np.full(n, self.margin_m)
        if vel_meas is None:
            return base, base.copy()
        v = np.nan_to_num(np.asarray(vel_meas, dtype=float).reshape(-1, 3), nan=0.0, posinf=0.0, neginf=0.0)
        up = np.maximum(v[:, 2], 0.0)
        r = np.hypot(pos[:, 0], pos[:, 1])
        radial = np.where(r > 1e-9, (v[:, 0] * pos[:, 0] + v[:, 1] * pos[:, 1]) / np.maximum(r, 1e-9),
                          np.hypot(v[:, 0], v[:, 1]))
        if self.polygon is not None:       # towards the nearest polygon edge
            _, _, inward = nearest_on_boundary(pos[:, :2], self.polygon)
            radial = np.maximum(radial, -np.sum(v[:, :2] * inward, axis=1))
        out = np.maximum(radial, 0.0)
        # never more than half the room the fence leaves (a fast climb under a low ceiling must
        # not turn into a setpoint near the ground)
        room_up = 0.5 * max(self.max_altitude_m - self.margin_m, 0.0)
        room_out = 0.5 * max(self.max_distance_m - self.margin_m, 0.0)
        return (base + np.minimum(up * REACT_S + up ** 2 / (2 * BRAKE_MPS2), room_up),
                base + np.minimum(out * REACT_S + out ** 2 / (2 * BRAKE_MPS2), room_out))

    def clamp_positions(self, pos: np.ndarray, vel_meas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Setpoint positions (N, 3) moved margin_m inside the fence; returns (clamped, moved mask).

        With ``vel_meas`` (the vehicles' measured velocities) the margin grows by each vehicle's
        braking distance towards the boundary. Rows already inside and NaN rows are unchanged."""
        pos = np.asarray(pos, dtype=float).reshape(-1, 3)
        out = pos.copy()
        fin = np.all(np.isfinite(pos), axis=1)
        if not fin.any():
            return out, np.zeros(len(pos), bool)
        p = pos[fin].copy()
        m_up, m_out = self._margins(p, None if vel_meas is None else np.asarray(vel_meas).reshape(-1, 3)[fin])
        p[:, 2] = np.minimum(p[:, 2], self.max_altitude_m - m_up)
        xy = self._clamp_xy(p[:, :2], m_out)
        flat = np.column_stack([xy, np.zeros(len(xy))])
        lost = ~self.contains(flat)
        if lost.any():   # a braking margin wider than the fence: the plain margin for those rows
            xy[lost] = self._clamp_xy(p[lost, :2], np.full(int(lost.sum()), self.margin_m))
        p[:, :2] = xy
        out[fin] = p
        moved = np.zeros(len(pos), bool)
        moved[fin] = np.any(np.abs(p - pos[fin]) > 1e-9, axis=1)
        return out, moved

    def clamp(self, pos: np.ndarray, vel: np.ndarray | None = None, acc: np.ndarray | None = None,
              vel_meas: np.ndarray | None = None):
        """Clamp positions and drop the outward part of the feed-forward of the moved rows.

        Returns (pos, vel, acc, moved) with the same shapes as given (vel/acc None -> None)."""
        pos = np.asarray(pos, dtype=float).reshape(-1, 3)
        new_pos, moved = self.clamp_positions(pos, vel_meas)
        shift = new_pos - pos                                  # points inward for moved rows
        down = moved & (shift[:, 2] < 0)
        h = np.where(moved[:, None], shift[:, :2], 0.0)
        hn = np.linalg.norm(h, axis=1, keepdims=True)
        outward = np.where(hn > 1e-9, -h / np.maximum(hn, _EPS), 0.0)   # (N, 2)

        def trim(v):
            if v is None:
                return None
            v = np.array(v, dtype=float).reshape(-1, 3)
            v[down, 2] = np.minimum(v[down, 2], 0.0)
            along = np.sum(np.nan_to_num(v[:, :2]) * outward, axis=1)
            v[:, :2] -= np.maximum(along, 0.0)[:, None] * outward
            return v
        return new_pos, trim(vel), trim(acc), moved

    def onboard_limits(self, origins_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) max altitude above each vehicle's home and (N,) max distance from it, for the
        vehicles' own fences: the ceiling is the scenario's, the circle the smallest about the
        vehicle's home that holds the scenario's disc (so it never fires inside the fence)."""
        o = np.asarray(origins_enu, dtype=float).reshape(-1, 3)
        return self.max_altitude_m - o[:, 2], self.max_distance_m + np.hypot(o[:, 0], o[:, 1])


@dataclass
class SetpointFence:
    """The runner's hook: clamps each cycle's setpoints, one "geofence_clamp" event per vehicle."""
    fence: Geofence
    warned: set = field(default_factory=set)
    clamps: int = 0

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "SetpointFence | None":
        fence = Geofence.from_spec(scenario.geofence)
        return None if fence is None else cls(fence)

    def apply(self, sp, t: float, events: list, vel_meas: np.ndarray | None = None):
        """A FleetSetpoint inside the fence; appends an event the first time a vehicle is clamped.
        ``vel_meas``: the vehicles' measured velocities (braking distance added to the margin)."""
        pos, vel, acc, moved = self.fence.clamp(sp.pos, sp.vel, sp.acc, vel_meas)
        if not moved.any():
            return sp
        self.clamps += int(moved.sum())
        for i in np.flatnonzero(moved):
            if int(i) not in self.warned:
                self.warned.add(int(i))
                events.append({"t": float(t), "vehicle": int(i), "event": "geofence_clamp",
                               "detail": f"setpoint {np.round(sp.pos[i], 2).tolist()} outside the fence, "
                                         f"sent {np.round(pos[i], 2).tolist()}"})
        return type(sp)(pos=pos, vel=vel, acc=acc)

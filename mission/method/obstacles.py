"""Obstacles as shapes with vectorised queries over P points x O obstacles (ENU metres).

Shapes (all with a vertical axis):
- ellipsoid: centre c, semi-axes (a, b, h); cross-section at z is an ellipse scaled by
  sqrt(1 - ((z - c_z)/h)^2).
- hemisphere: the upper half of a ball of radius r on its base plane z = c_z; below the base the
  cross-section is taken as the base disc (it is underground in every scenario).
- cylinder: base centre c, radius r, height h (radii = (r, r, h)); constant cross-section on
  [c_z, c_z + h].

Distances:
- planar (to the cross-section outline at the point's altitude): exact for circles; for ellipses
  the first-order distance f/|grad f| with f = sqrt((x/a)^2 + (y/b)^2) - 1 (exact on the outline,
  monotone, accurate near it). +inf where the obstacle has no cross-section at that altitude.
- 3D signed distance to the surface (negative inside): exact for hemisphere and cylinder; for the
  ellipsoid the standard first-order estimate k0 (k0 - 1) / k1 with k0 = |p/r|, k1 = |p/r^2|
  (exact for spheres and on the surface; for the paper's elongated (5, 5, 30) ellipsoid it is
  conservative at 0.2-3 m: a few % low on the sides, up to ~25 % low near the pointed top).
Poses: constant velocity (centre + v t), or waypoints (t, x, y, z) linear between, held at the ends.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mission.config.types import ObstacleSpec
from mission.method import kernels

KINDS = {"ellipsoid": 0, "hemisphere": 1, "cylinder": 2}


@dataclass(frozen=True)
class PlanarQuery:
    rho: np.ndarray          # (P, O) planar distance to the cross-section outline, m (inf: none)
    normal: np.ndarray       # (P, O, 2) outward unit normal in the horizontal plane (ENU x, y)
    exists: np.ndarray       # (P, O) bool: the obstacle has a cross-section at this altitude
    footprint_rho: np.ndarray     # (P, O) planar distance to the footprint outline, any altitude
    footprint_normal: np.ndarray  # (P, O, 2) its outward unit normal
    above: np.ndarray        # (P, O) height over the obstacle's top, m


class Obstacles:
    def __init__(self, kind: np.ndarray, center: np.ndarray, radii: np.ndarray,
                 velocity: np.ndarray, waypoints: tuple[np.ndarray | None, ...]):
        self.kind = kind                 # (O,) int codes, see KINDS
        self.center0 = center            # (O, 3) centre (cylinder: base centre) at t = 0
        self.radii = radii               # (O, 3)
        self.velocity0 = velocity        # (O, 3)
        self.waypoints = waypoints       # per obstacle: (K, 4) array or None
        self.n = kind.shape[0]
        self._pose_t = None               # cache: centres at the last queried time
        self._pose = None
        # per-obstacle constants of the queries (the field asks every sub-step)
        self._moving = bool(np.any(velocity != 0.0)) or any(wp is not None for wp in waypoints)
        self._hemi = kind == KINDS["hemisphere"]
        self._cyl = kind == KINDS["cylinder"]
        self._rim = np.where(self._cyl, radii[:, 0], 0.0)

    @classmethod
    def from_specs(cls, specs: tuple[ObstacleSpec, ...]) -> "Obstacles":
        kinds, centers, radii, vels, wps = [], [], [], [], []
        for i, s in enumerate(specs):
            if s.kind not in KINDS:
                raise ValueError(f"obstacles[{i}].kind: unknown {s.kind!r}; expected one of {tuple(KINDS)}")
            c = np.asarray(s.center, dtype=float)
            r = np.asarray(s.radii, dtype=float)
            v = np.asarray(s.velocity, dtype=float)
            for name, arr in (("center", c), ("radii", r), ("velocity", v)):
                if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                    raise ValueError(f"obstacles[{i}].{name}: need 3 finite numbers, got {getattr(s, name)!r}")
            if np.any(r <= 0):
                raise ValueError(f"obstacles[{i}].radii: all must be > 0, got {s.radii!r}")
            if s.kind == "hemisphere" and not np.allclose(r, r[0]):
                raise ValueError(f"obstacles[{i}].radii: a hemisphere needs equal radii, got {s.radii!r}")
            wp = None
            if len(s.waypoints):
                wp = np.asarray(s.waypoints, dtype=float)
                if wp.ndim != 2 or wp.shape[1] != 4 or not np.all(np.isfinite(wp)):
                    raise ValueError(f"obstacles[{i}].waypoints: need rows (t, x, y, z), got {s.waypoints!r}")
                if np.any(np.diff(wp[:, 0]) <= 0):
                    raise ValueError(f"obstacles[{i}].waypoints: times must increase, got {wp[:, 0].tolist()}")
            kinds.append(KINDS[s.kind])
            centers.append(c)
            radii.append(r)
            vels.append(v)
            wps.append(wp)
        def rows(x):
            return np.array(x, dtype=float).reshape(-1, 3)
        return cls(np.array(kinds, dtype=int), rows(centers), rows(radii), rows(vels), tuple(wps))

    # ---- poses -------------------------------------------------------------------------------
    def centers(self, t: float) -> np.ndarray:
        """(O, 3) centre (cylinder: base centre) at time t (a fresh array)."""
        return self._centers(t).copy()

    def _centers(self, t: float) -> np.ndarray:
        """centers(t), shared: not to be written to."""
        if not self._moving:
            return self.center0
        if self._pose_t != t:
            c = self.center0 + self.velocity0 * t
            for i, wp in enumerate(self.waypoints):
                if wp is not None:
                    c[i] = [np.interp(t, wp[:, 0], wp[:, k]) for k in (1, 2, 3)]
            self._pose_t, self._pose = t, c       # every query of one field evaluation shares t
        return self._pose

    def top(self, t: float) -> np.ndarray:
        """(O,) altitude of each obstacle's top, m."""
        return self._centers(t)[:, 2] + self.radii[:, 2]

    def footprint(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Largest horizontal cross-section: centre xy (O, 2) and semi-axes (O, 2)."""
        return self.centers(t)[:, :2], self.radii[:, :2].copy()

    # ---- queries -----------------------------------------------------------------------------
    def cross_section(self, z: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Semi-axes (P, O, 2) of each obstacle's cross-section at altitudes z (P,), and exists (P, O).
        Full ellipse for an ellipsoid; constant for a cylinder and below a hemisphere's base."""
        c, radii, hemi, cyl, _ = self.kernel_args(t)
        return kernels.cross_section(np.ascontiguousarray(z, dtype=float).reshape(-1), c, radii, hemi, cyl)

    def kernel_args(self, t: float) -> tuple:
        """(centres (O, 3) at t, radii, hemisphere and cylinder flags, cylinder rims): the obstacles
        as mission.method.kernels takes them."""
        return self._centers(t), self.radii, self._hemi, self._cyl, self._rim

    def planar(self, points: np.ndarray, t: float) -> PlanarQuery:
        """Planar distance and outward normal to each cross-section at the points' altitudes,
        and to each footprint (first-order distance to the ellipse outline, module docstring;
        at an ellipse's centre -min(a) along +x).

        Above an obstacle's top, rho is the distance to the top's outline (the apex point of an
        ellipsoid or dome, the rim of a cylinder): hypot(planar distance to it, z - top). It
        equals the cross-section distance at the top, so the repulsion fades with height instead
        of vanishing in one step as the cross-section shrinks to nothing (a step the vehicles
        would have to fly). Below the bottom (underground) rho is +inf.
        """
        p = np.ascontiguousarray(points, dtype=float)
        rho, normal, exists, rho_fp, normal_fp, above = kernels.planar(p, *self.kernel_args(t))
        return PlanarQuery(rho=rho, normal=normal, exists=exists, footprint_rho=rho_fp,
                           footprint_normal=normal_fp, above=above)

    def footprint_planar(self, points: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Planar distance (P, O) and outward normal (P, O, 2) to each footprint outline, any altitude."""
        pq = self.planar(points, t)
        return pq.footprint_rho, pq.footprint_normal

    def distance(self, points: np.ndarray, t: float) -> np.ndarray:
        """(P, O) signed 3D distance to each obstacle's surface, m (negative inside)."""
        p = np.asarray(points, dtype=float)
        c = self.centers(t)
        d = p[:, None, :] - c[None, :, :]                              # (P, O, 3)
        r = self.radii[None, :, :]
        kind = self.kind[None, :]
        # ellipsoid: first-order estimate (module docstring)
        k0 = np.sqrt(((d / r) ** 2).sum(axis=2))
        k1 = np.sqrt(((d / r ** 2) ** 2).sum(axis=2))
        ell = np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.where(k1 > 1e-12, k1, 1.0), -np.min(r, axis=2))
        # hemisphere: exact
        rad = r[..., 0]
        planar = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
        dz = d[..., 2]
        full = np.sqrt(planar ** 2 + dz ** 2)
        above_out = full - rad
        above_in = -np.minimum(rad - full, dz)
        hemi_above = np.where(full >= rad, above_out, above_in)
        hemi_below = np.sqrt(np.maximum(planar - rad, 0.0) ** 2 + dz ** 2)
        hemi = np.where(dz >= 0, hemi_above, hemi_below)
        # cylinder: exact capped-cylinder signed distance
        half = 0.5 * r[..., 2]
        dr = planar - rad
        dzc = np.abs(dz - half) - half
        outside = np.sqrt(np.maximum(dr, 0.0) ** 2 + np.maximum(dzc, 0.0) ** 2)
        cyl = outside + np.minimum(np.maximum(dr, dzc), 0.0)
        return np.where(kind == 0, ell, np.where(kind == 1, hemi, cyl))

    def contains(self, points: np.ndarray, t: float) -> np.ndarray:
        """(P, O) bool: each point strictly inside each obstacle at time t; a point on a hemisphere's
        or cylinder's base plane within its rim counts as inside (a vehicle standing on the ground
        there would start in the obstacle). The loader's check of spawn points and goals."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        d = p[:, None, :] - self._centers(t)[None, :, :]               # (P, O, 3)
        r = self.radii[None, :, :]
        ell = np.sum((d / r) ** 2, axis=2) < 1.0
        hemi = (np.linalg.norm(d, axis=2) < r[..., 0]) & (d[..., 2] >= 0.0)
        cyl = (np.hypot(d[..., 0], d[..., 1]) < r[..., 0]) & (d[..., 2] >= 0.0) & (d[..., 2] <= r[..., 2])
        kind = self.kind[None, :]
        return np.where(kind == KINDS["ellipsoid"], ell, np.where(kind == KINDS["hemisphere"], hemi, cyl))

    def surface_distance(self, points: np.ndarray, t: float) -> np.ndarray:
        """(P,) min over obstacles of the signed 3D surface distance; +inf with no obstacles."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        if self.n == 0:
            return np.full(p.shape[0], np.inf)
        return self.distance(p, t).min(axis=1)

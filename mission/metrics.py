"""Flight metrics, computed on *measured* vehicle positions (never on the reference).

Definitions (method.md, "Metrics"):
- formation error delta_sigma(t) = (1/M) sum over the M constraint edges of |d_ij(t) - d*_ij|
  (the paper divides by n instead; that variant is reported as ``formation_error_paper_*``);
- edge error: the worst |d_ij - d*_ij| over *all* vehicle pairs, not only the constraint edges;
- clearance: 3D distance from each vehicle to the nearest obstacle surface (negative inside);
- settle time: the first time from which every active vehicle stays within the goal tolerance.
"""
from __future__ import annotations

import numpy as np

from mission.config import Scenario
from mission.obstacles import Obstacles
from mission.trajectory import Trajectory


def _pair_indices(n: int) -> np.ndarray:
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1)


def _edge_errors(pos: np.ndarray, edges: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """(T, E) |d_ij - d*_ij| for the given edges."""
    if len(edges) == 0:
        return np.zeros((pos.shape[0], 0))
    d = np.linalg.norm(pos[:, edges[:, 0]] - pos[:, edges[:, 1]], axis=-1)
    return np.abs(d - desired[None, :])


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Row-wise mean over masked columns; NaN where a row has none."""
    count = mask.sum(axis=1)
    total = np.where(mask, values, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def time_series(traj: Trajectory, scenario: Scenario, edges: np.ndarray, desired: np.ndarray) -> dict:
    """Per-sample series the report and the plots share: formation error, clearance, separation, tilt."""
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    desired = np.asarray(desired, dtype=float).reshape(-1)
    active = traj.active
    edge_active = active[:, edges[:, 0]] & active[:, edges[:, 1]] if len(edges) else np.zeros((len(traj.t), 0), bool)
    edge_err = _edge_errors(traj.pos, edges, desired)
    formation_error = _masked_mean(edge_err, edge_active)

    n = traj.n_vehicles
    pairs = _pair_indices(n)
    offsets = scenario.formation.offsets
    if len(pairs):
        pair_desired = np.linalg.norm(offsets[pairs[:, 0]] - offsets[pairs[:, 1]], axis=-1)
        pair_active = active[:, pairs[:, 0]] & active[:, pairs[:, 1]]
        pair_dist = np.linalg.norm(traj.pos[:, pairs[:, 0]] - traj.pos[:, pairs[:, 1]], axis=-1)
        pair_err = np.where(pair_active, np.abs(pair_dist - pair_desired[None, :]), np.nan)
        separation = np.where(pair_active, pair_dist, np.inf).min(axis=1)
        worst_pair_error = np.nanmax(np.where(np.isnan(pair_err), -np.inf, pair_err), axis=1)
    else:
        separation = np.full(len(traj.t), np.inf)
        worst_pair_error = np.zeros(len(traj.t))

    obstacles = Obstacles.from_specs(scenario.obstacles)
    clearance = np.stack([obstacles.surface_distance(p, t) for t, p in zip(traj.t, traj.pos)]) \
        if len(traj.t) else np.zeros((0, n))
    clearance = np.where(active, clearance, np.inf)
    tilt = np.where(active, traj.tilt, 0.0)
    dist_to_goal = np.linalg.norm(traj.pos - scenario.goals[None], axis=-1)
    return dict(t=traj.t, formation_error=formation_error,
                formation_error_paper=np.where(edge_active, edge_err, 0.0).sum(axis=1) / max(n, 1),
                worst_pair_error=worst_pair_error, clearance=clearance, separation=separation,
                tilt=tilt, dist_to_goal=np.where(active, dist_to_goal, 0.0))


def settle_time(t: np.ndarray, dist_to_goal: np.ndarray, tolerance: float) -> float | None:
    """First time after which every vehicle stays within tolerance of its goal; None if never."""
    inside = (dist_to_goal <= tolerance).all(axis=1)
    if len(t) == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if len(outside) == 0 else outside[-1] + 1
    return float(t[first])


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def compute_metrics(traj: Trajectory, scenario: Scenario, edges: np.ndarray, desired: np.ndarray) -> dict:
    """The report's metric block (JSON-ready: floats, bools, None)."""
    s = time_series(traj, scenario, edges, desired)
    settle = settle_time(traj.t, s["dist_to_goal"], scenario.goal_tolerance_m)
    speed = np.linalg.norm(traj.vel, axis=-1)
    speed = np.where(traj.active, speed, 0.0)
    fe = s["formation_error"]
    fe_finite = fe[np.isfinite(fe)]
    return {
        "reached": settle is not None,
        "settle_time_s": settle,
        "formation_error_max_m": _finite_or_none(fe_finite.max()) if len(fe_finite) else None,
        "formation_error_mean_m": _finite_or_none(fe_finite.mean()) if len(fe_finite) else None,
        "formation_error_paper_max_m": _finite_or_none(s["formation_error_paper"].max()) if len(traj.t) else None,
        "edge_error_max_m": _finite_or_none(s["worst_pair_error"].max()) if len(traj.t) else None,
        "min_clearance_m": _finite_or_none(s["clearance"].min()) if len(traj.t) else None,
        "min_separation_m": _finite_or_none(s["separation"].min()) if len(traj.t) else None,
        "max_tilt_rad": _finite_or_none(s["tilt"].max()) if len(traj.t) else None,
        "max_speed_mps": _finite_or_none(speed.max()) if len(traj.t) else None,
        "final_goal_distance_max_m": _finite_or_none(s["dist_to_goal"][-1].max()) if len(traj.t) else None,
        "coordinator_step_ms_median": _finite_or_none(np.median(traj.step_ms)) if len(traj.step_ms) else None,
        "coordinator_step_ms_max": _finite_or_none(np.max(traj.step_ms)) if len(traj.step_ms) else None,
        "duration_s": _finite_or_none(traj.t[-1] - traj.t[0]) if len(traj.t) else 0.0,
        "samples": int(len(traj.t)),
    }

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

from mission.config.types import Scenario
from mission.method.obstacles import Obstacles
from mission.method.trajectory import FormationSegment, Trajectory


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


def _segments(traj: Trajectory, scenario: Scenario, edges, desired) -> list[tuple[np.ndarray, FormationSegment]]:
    """(row mask, segment) pairs covering the flight: the recorded formation changes, or the
    scenario's goals with the given edges throughout."""
    segs = list(traj.segments) or [FormationSegment(
        t_s=float(traj.t[0]) if len(traj.t) else 0.0, goals=np.asarray(scenario.goals, dtype=float),
        edges=np.asarray(edges, dtype=int).reshape(-1, 2), desired=np.asarray(desired, dtype=float).reshape(-1))]
    starts = [seg.t_s for seg in segs[1:]] + [np.inf]
    rows = [(traj.t >= (seg.t_s if k else -np.inf)) & (traj.t < end) for k, (seg, end) in enumerate(zip(segs, starts))]
    return list(zip(rows, segs))


def time_series(traj: Trajectory, scenario: Scenario, edges: np.ndarray, desired: np.ndarray) -> dict:
    """Per-sample series the report and the plots share: formation error, clearance, separation,
    tilt, distance to goal; each sample judged against the formation valid at its time."""
    n_t, n = len(traj.t), traj.n_vehicles
    active = traj.active
    formation_error = np.full(n_t, np.nan)
    formation_error_paper = np.zeros(n_t)
    worst_pair_error = np.zeros(n_t)
    goals = np.zeros((n_t, n, 3))
    pairs = _pair_indices(n)
    for rows, seg in _segments(traj, scenario, edges, desired):
        if not rows.any():
            continue
        pos, act = traj.pos[rows], active[rows]
        goals[rows] = seg.goals
        if len(seg.edges):
            edge_active = act[:, seg.edges[:, 0]] & act[:, seg.edges[:, 1]]
            edge_err = _edge_errors(pos, seg.edges, seg.desired)
            formation_error[rows] = _masked_mean(edge_err, edge_active)
            formation_error_paper[rows] = np.where(edge_active, edge_err, 0.0).sum(axis=1) / max(n, 1)
        if len(pairs):
            pair_desired = np.linalg.norm(seg.goals[pairs[:, 0]] - seg.goals[pairs[:, 1]], axis=-1)
            pair_active = act[:, pairs[:, 0]] & act[:, pairs[:, 1]]
            pair_dist = np.linalg.norm(pos[:, pairs[:, 0]] - pos[:, pairs[:, 1]], axis=-1)
            worst_pair_error[rows] = np.where(pair_active, np.abs(pair_dist - pair_desired[None, :]), 0.0).max(axis=1)
    if len(pairs):
        pair_active = active[:, pairs[:, 0]] & active[:, pairs[:, 1]]
        pair_dist = np.linalg.norm(traj.pos[:, pairs[:, 0]] - traj.pos[:, pairs[:, 1]], axis=-1)
        separation = np.where(pair_active, pair_dist, np.inf).min(axis=1)
    else:
        separation = np.full(n_t, np.inf)

    obstacles = Obstacles.from_specs(scenario.obstacles)
    clearance = np.stack([obstacles.surface_distance(p, t) for t, p in zip(traj.t, traj.pos)]) \
        if n_t else np.zeros((0, n))
    clearance = np.where(active, clearance, np.inf)
    tilt = np.where(active, traj.tilt, 0.0)
    dist_to_goal = np.linalg.norm(traj.pos - goals, axis=-1)
    return dict(t=traj.t, formation_error=formation_error, formation_error_paper=formation_error_paper,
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
        # a formation with nobody left in it (every vehicle dropped) has not reached anything
        "reached": settle is not None and bool(len(traj.t) and traj.active[-1].any()),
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

"""The coordinator's trajectories are pinned: fixed sequences of Coordinator.step on shipped
scenarios must reproduce the setpoints recorded in data/coordinator_equivalence.npz within 1e-9 m
(m/s, m/s^2), so a change meant only to make the step cheaper cannot move a trajectory.

The vehicles are a deterministic stand-in (no sim_vehicle physics): each measured position moves
a fixed fraction of the way to its reference every period, at most at a per-vehicle speed, so
the leash engages and vehicle 0 (the slow one) hits the hard clamp. The runs also cover
skipped cycles (catch-up sub-steps), a telemetry gap, a lost vehicle (reconfiguration and the
ramped constraint lengths), the sparse solver (100 vehicles) and moving obstacles. No shipped
flight stalls, so the field (stall detection, vortices) is pinned on its own as well: one drone
held on the line in front of a tall cylinder, five flying across three obstacle shapes.

A change that moves the trajectories on purpose re-records the fixture and says why here and in
its commit: python tests/mission/method/test_coordinator_equivalence.py --record
- swarm100 was re-recorded when the large-fleet constraint solve became a direct banded Cholesky:
  the cached LU with iterative refinement before it stopped at a relative residual of 1e-8, an
  error its recording carried (2.5e-6 m by the last period). That same code refined to 1e-14
  agrees with the direct solve to 4e-11 m; the other runs were unchanged, bit for bit.
- All runs were re-recorded on an AMD EPYC (AVX2, FMA) host: numpy's SIMD reductions and
  OpenBLAS's kernels are chosen per CPU, and the recording's host rounded differently (triangle,
  cylinders, moving_obstacle: within 2.3e-11 m; swarm100: 1.9e-8 m, LAPACK's banded Cholesky;
  pentagon: 4.6e-3 m). The code was the same: the numpy implementation before mission.method.kernels and
  the kernels agree bit for bit on both hosts.
- triangle and pentagon were re-recorded when the reference's tilt cone stopped refusing every
  pull while the offset alone (constraint correction + drag at speed) lay outside it: a pull that
  leads back into the cone is taken (reference.feasible_scale). Both runs' slow vehicle 0 puts
  the offset there (moved by up to 0.13 / 0.18 m); the other runs were unchanged, bit for bit.
- Not re-recorded when the large-fleet solve became a supernodal sparse Cholesky in
  minimum-degree order (mission.method.kernels.sparse_cholesky, 2-3x cheaper than the band it
  replaced): exact to rounding like the band, in another summation order (partial sums, fused
  multiply-adds), so swarm100 moves by 8.8e-9 m, within SOLVER_TOL (the band moved it by
  1.9e-8 m across CPUs); the other runs (dense solves) are unchanged, bit for bit.

Where the pin holds. The pentagon run is ill-conditioned: its lost
vehicle and slow leader keep the limits switching (feasible scales, clamps), so a 1e-12 m change of
the start moves it by 0.01-0.14 m (measured with the vehicle lost at period 250, 280, 300 or 320).
It is pinned only where this host reproduces the recording's arithmetic (the triangle run equal
bit for bit), and skipped with that reason elsewhere; the other runs hold across hosts within TOL
(swarm100 within SOLVER_TOL, as its sparse solve rounds differently).
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest

from contracts.fleet import FleetState
from mission.config.load import load_scenario
from mission.config.types import FieldParams, ObstacleSpec
from mission.method.coordinator import Coordinator
from mission.method.field import Field
from mission.method.obstacles import Obstacles

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
FIXTURE = Path(__file__).resolve().parent / "data" / "coordinator_equivalence.npz"
TOL = 1e-9
SOLVER_TOL = 1e-7          # swarm100: its sparse Cholesky rounds unlike the band it replaced (8.8e-9 m), as CPUs do (1.9e-8 m)
ILL_CONDITIONED = {"pentagon"}
FOLLOW_GAIN = 0.3          # fraction of the reference error a stand-in vehicle closes per period
SLOW_SPEED_MPS = 3.0       # vehicle 0 flies at most this fast (the reference runs ahead of it)
FAST_SPEED_MPS = 8.0

# name: (config, periods, record every, {period: vehicle lost}, periods skipped before these
# (catch-up), (vehicle, first, last period) of NaN telemetry)
RUNS = {
    "triangle": ("triangle", 900, 5, {}, {200: 3, 420: 12}, (1, 300, 310)),
    "pentagon": ("pentagon", 900, 5, {300: 2}, {500: 4}, (3, 100, 104)),
    "cylinders": ("cylinders", 1000, 5, {}, {}, None),
    "moving_obstacle": ("moving_obstacle", 800, 5, {}, {}, None),
    "swarm100": ("swarm100", 60, 6, {30: 17}, {45: 2}, None),
}


@functools.cache
def run(name: str) -> dict[str, np.ndarray]:
    """The recorded setpoints (pos, vel, acc: (K, N, 3)) and vortex states (K, O) of one run."""
    config, periods, every, lost, skipped, gap = RUNS[name]
    sc = load_scenario(CONFIGS / f"{config}.yaml")
    n = sc.vehicles.count
    meas = np.asarray(sc.vehicles.spawn, dtype=float).copy()
    coord = Coordinator(sc, meas)
    vmax = np.full(n, FAST_SPEED_MPS)
    vmax[0] = SLOW_SPEED_MPS
    period = 1.0 / sc.rate_hz
    out = {k: [] for k in ("pos", "vel", "acc", "vortex")}
    tick = 0
    for k in range(periods):
        tick += 1 + skipped.get(k, 0)
        t = tick * period
        if k in lost:
            coord.remove_vehicle(lost[k])
        pos = meas.copy()
        healthy = np.ones(n, bool)
        if gap is not None and gap[1] <= k <= gap[2]:
            pos[gap[0]] = np.nan
            healthy[gap[0]] = False
        sp = coord.step(t, FleetState(t=t, pos=pos, vel=np.zeros((n, 3)), tilt=np.zeros(n), healthy=healthy))
        move = np.nan_to_num(FOLLOW_GAIN * (sp.pos - meas))
        norm = np.linalg.norm(move, axis=1, keepdims=True)
        meas = meas + move * np.minimum(1.0, (vmax * period)[:, None] / np.maximum(norm, 1e-12))
        if k % every == 0:
            for key, val in (("pos", sp.pos), ("vel", sp.vel), ("acc", sp.acc), ("vortex", coord.field.vortex)):
                out[key].append(np.array(val))
    return {key: np.array(val) for key, val in out.items()}


FIELD_STEPS = 300
FIELD_PARAMS = FieldParams(eta=100.0, vertical_gain=2.0, vortex_gain=3.0, stall_speed_mps=0.3, stall_time_s=1.0)
FIELD_OBSTACLES = (ObstacleSpec("cylinder", (20.0, 0.0, 0.0), (2.0, 2.0, 40.0)),
                   ObstacleSpec("ellipsoid", (10.0, 12.0, 0.0), (4.0, 3.0, 15.0)),
                   ObstacleSpec("hemisphere", (0.0, 0.0, 0.0), (5.0, 5.0, 5.0), velocity=(0.5, 0.2, 0.0)))


def field_run() -> dict[str, np.ndarray]:
    """Field.force (goal, avoid: (K, 6, 3)) and vortex states (K, 3) along fixed paths."""
    f = Field(FIELD_PARAMS, Obstacles.from_specs(FIELD_OBSTACLES), 6)
    start = np.array([[15.5, 0.0, 10.0], [0.0, 12.0, 4.0], [0.0, 12.0, 16.0],
                      [-6.0, -4.0, 2.0], [8.0, -6.0, 6.0], [20.0, 6.0, 30.0]])
    vel = np.array([[0.0, 0.0, 0.0], [2.0, 0.1, 0.0], [2.0, -0.1, 0.0],
                    [1.5, 0.5, 0.2], [0.5, 1.8, 0.0], [0.0, -1.0, 0.5]])
    goals = start + 30.0 * vel
    goals[0] = [40.0, 0.0, 10.0]
    out = {k: [] for k in ("goal", "avoid", "vortex")}
    for k in range(FIELD_STEPS):
        f_goal, f_avoid = f.force(start + vel * 0.01 * k, vel, goals, 0.01 * k, 0.01, np.arange(6))
        for key, val in (("goal", f_goal), ("avoid", f_avoid), ("vortex", f.vortex)):
            out[key].append(np.array(val))
    return {key: np.array(val) for key, val in out.items()}


def test_field_matches_the_recorded_one():
    ref = np.load(FIXTURE)
    got = field_run()
    for key in ("goal", "avoid"):
        # relative too: a drone inside the hemisphere is pushed out with ~1e6 m/s^2
        np.testing.assert_allclose(got[key], ref[f"field/{key}"], rtol=1e-12, atol=TOL, err_msg=key)
    np.testing.assert_array_equal(got["vortex"], ref["field/vortex"])


@pytest.mark.parametrize("name", RUNS)
def test_setpoints_match_the_recorded_ones(name):
    ref = np.load(FIXTURE)
    if name in ILL_CONDITIONED and not all(np.array_equal(run("triangle")[key], ref[f"triangle/{key}"], equal_nan=True)
                                           for key in ("pos", "vel", "acc")):
        pytest.skip(f"{name} is pinned only on the recording's arithmetic (a 1e-12 m change of its start "
                    "moves it by centimetres), and this host rounds the triangle run differently")
    got = run(name)
    atol = SOLVER_TOL if name == "swarm100" else TOL
    for key in ("pos", "vel", "acc"):
        np.testing.assert_allclose(got[key], ref[f"{name}/{key}"], rtol=0.0, atol=atol, equal_nan=True,
                                   err_msg=f"{name} {key}")
    np.testing.assert_array_equal(got["vortex"], ref[f"{name}/vortex"])


def test_the_runs_cover_what_they_claim():
    ref = np.load(FIXTURE)
    assert np.any(ref["field/vortex"] != 0)                                  # a stall escaped by a vortex
    assert np.all(np.isnan(ref["pentagon/pos"][-1, 2]))                      # vehicle 2 dropped


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    FIXTURE.parent.mkdir(exist_ok=True)
    runs = {name: run(name) for name in RUNS} | {"field": field_run()}
    np.savez_compressed(FIXTURE, **{f"{name}/{key}": val for name, out in runs.items() for key, val in out.items()})
    print(f"recorded {FIXTURE}")

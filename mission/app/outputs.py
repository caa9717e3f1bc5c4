"""What every flight leaves behind: report.json, the plots and the compact trajectory file.

Shared by `formation run --fast`, `formation run` over UDP, `formation fly` and `formation replay`,
so the three produce the same keys computed the same way.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from mission.app.report import write_json_atomic
from mission.config.types import Scenario
from mission.method.metrics import compute_metrics, time_series
from mission.method.obstacles import Obstacles
from mission.method.trajectory import Trajectory


def scenario_params(scenario: Scenario) -> dict:
    """The parameters a run used, for the report."""
    return {
        "param_set": scenario.param_set,
        "field": asdict(scenario.field),
        "constraints": asdict(scenario.constraints),
        "limits": asdict(scenario.limits),
        "rate_hz": scenario.rate_hz,
        "dt_s": scenario.dt_s,
        "seed": scenario.seed,
        "n_vehicles": scenario.vehicles.count,
        "target": list(scenario.target),
    }


def write_outputs(out_dir: str | Path, traj: Trajectory, scenario: Scenario, edges: np.ndarray,
                  desired: np.ndarray, extra: dict | None = None, plots: bool = True) -> dict:
    """Compute metrics, write report.json (atomically), plots and trajectory.npz; return the report."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"scenario": scenario.name, "config": scenario.source, "method": scenario.method}
    report.update(compute_metrics(traj, scenario, edges, desired))
    report["params"] = scenario_params(scenario)
    report["events"] = list(traj.events)
    if extra:
        report.update(extra)
    traj.save(out / "trajectory.npz")
    if plots:
        from mission.app.plots import write_plots   # matplotlib takes ~1.5 s to import: only when plotting
        series = time_series(traj, scenario, edges, desired)
        obstacles = Obstacles.from_specs(scenario.obstacles)
        centers = [np.array([obstacles.centers(t)[k] for t in traj.t]) for k in range(len(scenario.obstacles))]
        report["plots"] = [p.name for p in write_plots(out, traj, scenario, series, centers)]
    write_json_atomic(out / "report.json", report)
    return report

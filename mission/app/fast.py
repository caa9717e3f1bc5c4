"""`formation run --fast`: a flight in this process against the built-in vehicle model (no network,
no vehicle processes), as fast as the CPU allows; `compare` and `sweep` run their flights this way."""
from __future__ import annotations

from pathlib import Path

from mission.app.progress import Progress
from mission.config.types import Scenario


def run_fast(scenario: Scenario, out_dir: Path | None, show_progress: bool = True, plots: bool = True) -> dict:
    """Coordinator in-process against the built-in vehicle model, as fast as the CPU allows."""
    from mission.app.inproc import InProcessFleet
    from mission.app.outputs import write_outputs
    from mission.app.runner import fly_mission
    from mission.method.registry import make_controller

    fleet = InProcessFleet(scenario)
    controller = make_controller(scenario, fleet.state().pos, drag_per_s=fleet.drag_per_s)
    progress = Progress(scenario.duration_s, f"{scenario.name} (fast)") if show_progress else None
    traj = fly_mission(scenario, fleet, controller, progress=progress)
    if progress:
        progress.done()
    extra = {"mode": "fast"}
    if out_dir is None:
        from mission.method.metrics import compute_metrics
        report = {"scenario": scenario.name, "method": scenario.method, **extra}
        report.update(compute_metrics(traj, scenario, controller.edges, controller.desired))
        return report
    return write_outputs(out_dir, traj, scenario, controller.edges, controller.desired, extra=extra, plots=plots)

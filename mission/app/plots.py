"""Plots of a flight: 3D trajectories with obstacles, formation error, tilt, clearance vs time."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: runs headless in CI and on ground-station laptops alike
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mission.config.types import ObstacleSpec, Scenario  # noqa: E402
from mission.method.trajectory import Trajectory  # noqa: E402


def _obstacle_surface(spec: ObstacleSpec, center: np.ndarray, res: int = 24):
    """Wireframe (X, Y, Z) grids of an obstacle's surface above the ground."""
    a, b, c = spec.radii
    u = np.linspace(0, 2 * np.pi, res)
    if spec.kind == "cylinder":
        h = np.linspace(0, c, 8)
        uu, hh = np.meshgrid(u, h)
        return center[0] + a * np.cos(uu), center[1] + b * np.sin(uu), center[2] + hh
    v = np.linspace(0, np.pi / 2, res // 2)  # upper half: hemispheres and ground-standing ellipsoids
    uu, vv = np.meshgrid(u, v)
    return (center[0] + a * np.cos(uu) * np.cos(vv), center[1] + b * np.sin(uu) * np.cos(vv),
            center[2] + c * np.sin(vv))


def write_plots(out_dir: str | Path, traj: Trajectory, scenario: Scenario, series: dict,
                obstacle_centers: list[np.ndarray]) -> list[Path]:
    """Write the four PNGs; ``obstacle_centers[k]`` is (T, 3) centre of obstacle k along the flight."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for spec, centers in zip(scenario.obstacles, obstacle_centers):
        picks = [0] if np.allclose(centers[0], centers[-1]) else [0, len(centers) - 1]
        for k, idx in enumerate(picks):
            X, Y, Z = _obstacle_surface(spec, centers[idx])
            ax.plot_wireframe(X, Y, Z, color="grey", alpha=0.35 if k == 0 else 0.15, linewidth=0.5)
    for i in range(traj.n_vehicles):
        p = traj.pos[:, i][traj.active[:, i]]
        if len(p):
            ax.plot(p[:, 0], p[:, 1], p[:, 2], label=f"vehicle {i + 1}", linewidth=1.2)
    goals = scenario.goals
    ax.scatter(goals[:, 0], goals[:, 1], goals[:, 2], marker="x", color="k", label="goals")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(f"{scenario.name}: trajectories ({scenario.method})")
    if traj.n_vehicles <= 12:
        ax.legend(loc="upper left", fontsize=7)
    written.append(out / "trajectories_3d.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    for key, ylabel, name in (("formation_error", "formation error Δσ [m]", "formation_error.png"),
                              ("tilt", "tilt [rad]", "tilt.png"),
                              ("clearance", "clearance to obstacles [m]", "clearance.png")):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        y = series[key]
        if y.ndim == 2:
            for i in range(y.shape[1]):
                yi = np.where(np.isfinite(y[:, i]), y[:, i], np.nan)
                ax.plot(traj.t, yi, linewidth=0.8, label=f"vehicle {i + 1}" if y.shape[1] <= 12 else None)
            if y.shape[1] <= 12:
                ax.legend(fontsize=7, ncol=4)
        else:
            ax.plot(traj.t, y, linewidth=1.0)
        if key == "clearance":
            ax.axhline(0.0, color="r", linewidth=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written

"""In-process fleet (`formation run --fast`): sim_vehicle's physics and onboard controller, no network.

Implements mission.runner.Fleet. Each vehicle's local NED frame has its origin at its spawn
point on the ground (as a real autopilot's EKF origin); the common ENU frame is spawn + local.
Vehicles start on the ground, armed, holding their spawn point. Physics steps at 250 Hz between
coordinator cycles; time is the simulation clock.
"""
from __future__ import annotations

import numpy as np

from bridge.frames import enu_to_ned, ned_to_enu
from mission.config import Scenario
from mission.runner import FleetSetpoint, FleetState
from sim_vehicle.controller import CascadedController, FlightLimits, SetpointBatch
from sim_vehicle.physics import QuadFleet, Wind

PHYSICS_DT = 1.0 / 250.0
# The autopilot's own velocity limits sit above the reference's speed cap, so the onboard
# controller never clips a feasible reference (PX4 users raise MPC_Z_VEL_MAX_* likewise).
VEL_LIMIT_MARGIN = 1.5


class InProcessFleet:
    def __init__(self, scenario: Scenario):
        self.n = scenario.vehicles.count
        self.spawn = np.asarray(scenario.vehicles.spawn, dtype=float)
        if self.spawn.shape != (self.n, 3):
            raise ValueError(f"vehicles.spawn must be ({self.n}, 3), got {self.spawn.shape}")
        wind = Wind(mean_ned_mps=tuple(enu_to_ned(np.asarray(scenario.sim.wind_enu_mps, dtype=float))),
                    gust_std_mps=scenario.sim.gust_std_mps)
        self.quads = QuadFleet(self.n, dt=PHYSICS_DT, wind=wind, seed=scenario.seed)
        v_max = min(VEL_LIMIT_MARGIN * scenario.limits.max_speed_mps + 1.0, 50.0)
        lim = FlightLimits.default(self.n)
        lim = FlightLimits(xy_vel_max=np.maximum(lim.xy_vel_max, v_max), z_vel_max_up=np.full(self.n, v_max),
                           z_vel_max_dn=np.full(self.n, v_max), tilt_max=lim.tilt_max)
        self.ctrl = CascadedController(self.n, limits=lim)
        nan3 = np.full((self.n, 3), np.nan)
        # hold the spawn point (local origin) until the first setpoint
        self._sp = SetpointBatch(pos=np.zeros((self.n, 3)), vel=nan3, acc=nan3.copy(),
                                 yaw=np.zeros(self.n), yaw_rate=np.full(self.n, np.nan))

    def state(self) -> FleetState:
        q = self.quads
        return FleetState(t=q.t, pos=self.spawn + ned_to_enu(q.pos), vel=ned_to_enu(q.vel),
                          tilt=q.tilt(), healthy=np.all(np.isfinite(q.pos), axis=1))

    def send(self, sp: FleetSetpoint) -> None:
        """Setpoints in the common ENU frame; a NaN row keeps that vehicle's previous setpoint."""
        given = np.all(np.isfinite(sp.pos), axis=1)
        pos = np.where(given[:, None], enu_to_ned(np.nan_to_num(sp.pos) - self.spawn), self._sp.pos)
        vel = np.where(given[:, None], enu_to_ned(sp.vel), self._sp.vel)
        acc = np.where(given[:, None], enu_to_ned(sp.acc), self._sp.acc)
        self._sp = SetpointBatch(pos=pos, vel=vel, acc=acc, yaw=self._sp.yaw, yaw_rate=self._sp.yaw_rate)

    def advance_to(self, t: float) -> FleetState:
        q = self.quads
        while q.t < t - 1e-9:
            q.step(self.ctrl.update(q.t, q, self._sp))
        return self.state()

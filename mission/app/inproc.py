"""In-process fleet (`formation run --fast`): sim_vehicle's physics and onboard controller, no network.

Implements contracts.fleet.Fleet. Each vehicle's local NED frame has its origin at its spawn
point on the ground (as a real autopilot's EKF origin); the common ENU frame is spawn + local.
Vehicles start on the ground, armed, holding their spawn point. Physics steps at 250 Hz between
coordinator cycles; time is the simulation clock.
"""
from __future__ import annotations

import numpy as np

from bridge.autopilots import strategy_for
from contracts.fleet import FleetSetpoint, FleetState
from contracts.frames import enu_to_ned, ned_to_enu
from mission.config.types import Scenario
from sim_vehicle.controller import CascadedController, FlightLimits, SetpointBatch
from sim_vehicle.models import persona_model, start_value
from sim_vehicle.personas import make_persona
from sim_vehicle.physics import QuadFleet, Wind, airframe_spread

PHYSICS_DT = 1.0 / 250.0


class InProcessFleet:
    def __init__(self, scenario: Scenario):
        self.n = scenario.vehicles.count
        self.spawn = np.asarray(scenario.vehicles.spawn, dtype=float)
        if self.spawn.shape != (self.n, 3):
            raise ValueError(f"vehicles.spawn must be ({self.n}, 3), got {self.spawn.shape}")
        wind = Wind(mean_ned_mps=tuple(enu_to_ned(np.asarray(scenario.sim.wind_enu_mps, dtype=float))),
                    gust_std_mps=scenario.sim.gust_std_mps, gust_length_m=scenario.sim.gust_length_m)
        # the vehicle model `formation run` would start (sim.airframe), with its tilt limit
        persona = make_persona(scenario.sim.persona)
        m = persona_model(persona, scenario.sim.airframe)
        spread = scenario.sim.airframe_spread
        self.quads = QuadFleet(self.n, m.airframe, dt=PHYSICS_DT, wind=wind, seed=scenario.seed, estimator=m.estimator,
                               origin_ned=enu_to_ned(self.spawn),
                               spread=airframe_spread(scenario.seed, np.arange(self.n), spread) if spread else None)
        # the same onboard limits `formation run` sets on the vehicles by parameter
        xy, up, dn = scenario.limits.onboard_velocity_limits()
        lim = FlightLimits(xy_vel_max=np.full(self.n, xy), z_vel_max_up=np.full(self.n, up),
                           z_vel_max_dn=np.full(self.n, dn), tilt_max=np.full(self.n, start_value(persona, m, "tilt_max")))
        self.ctrl = CascadedController(self.n, m.airframe, m.gains, lim)
        # what `formation run` learns from the same vehicles over MAVLink (their published airframe)
        params = {p.name: p.default for p in persona.params} | {p.name: p.default for p in m.airframe_params}
        drag = strategy_for(persona.autopilot, 1).uncompensated_drag_per_s(params.__getitem__)
        self.drag_per_s = np.full(self.n, drag)
        nan3 = np.full((self.n, 3), np.nan)
        # hold the spawn point (local origin) until the first setpoint
        self._sp = SetpointBatch(pos=np.zeros((self.n, 3)), vel=nan3, acc=nan3.copy(),
                                 yaw=np.zeros(self.n), yaw_rate=np.full(self.n, np.nan))
        self._retired = np.zeros(self.n, dtype=bool)
        # sim.gps_noise: white noise on the reported positions, as sim-vehicle's telemetry has it
        self._gps_noise_m = scenario.sim.gps_noise_m
        self._noise = np.random.default_rng([scenario.seed, 0x475053])

    def state(self) -> FleetState:
        q = self.quads
        # what the vehicles' estimators believe, as their telemetry reports
        pos = self.spawn + ned_to_enu(q.pos_estimate())
        if self._gps_noise_m > 0:
            pos = pos + self._noise.normal(0.0, self._gps_noise_m, pos.shape)
        return FleetState(t=q.t, pos=pos, vel=ned_to_enu(q.vel_estimate()),
                          tilt=q.tilt(), healthy=np.all(np.isfinite(q.pos), axis=1))

    def send(self, sp: FleetSetpoint) -> None:
        """Setpoints in the common ENU frame; a NaN row keeps that vehicle's previous setpoint."""
        given = np.all(np.isfinite(sp.pos), axis=1) & ~self._retired
        pos = np.where(given[:, None], enu_to_ned(np.nan_to_num(sp.pos) - self.spawn), self._sp.pos)
        vel = np.where(given[:, None], enu_to_ned(sp.vel), self._sp.vel)
        # the drag the onboard controller leaves uncompensated, fed forward as LinkFleet does
        drag = self.drag_per_s[:, None]
        acc = np.where(given[:, None], enu_to_ned(sp.acc + np.where(drag > 0, drag * sp.vel, 0.0)), self._sp.acc)
        stamp = np.where(given, self.quads.t, self._sp.stamp if self._sp.stamp is not None else np.nan)
        # stamped like the MAVLink vehicles' setpoints (carried along the feed-forward between cycles)
        self._sp = SetpointBatch(pos=pos, vel=vel, acc=acc, yaw=self._sp.yaw, yaw_rate=self._sp.yaw_rate,
                                 stamp=stamp)

    def retire(self, i: int, reason: str) -> None:
        """Land vehicle i where it is (its ground level is its spawn point's, local z = 0)."""
        self._retired[i] = True
        est = self.quads.pos_estimate()
        self._sp.pos[i] = [est[i, 0], est[i, 1], 0.0]
        self._sp.vel[i] = np.nan
        self._sp.acc[i] = np.nan

    def advance_to(self, t: float) -> FleetState:
        q = self.quads
        while q.t < t - 1e-9:
            q.step(self.ctrl.update(q.t, q, self._sp))
        return self.state()

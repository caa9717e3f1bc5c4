"""A setpoint carried along its own feed-forward: where a target given at some instant is age_s later.

Three places move a setpoint forward in time, each with its own cap on how far (the cap is the
caller's argument, with the caller's reason):

- bridge.fleet (latency compensation, MAX_LEAD_S): a setpoint for mission time t reaches a vehicle
  already further on its clock; only the position is moved (the velocity moved by the acceleration
  too could pass the coordinator's speed cap);
- bridge.linkcore (keepalives, KEEPALIVE_CARRY_MAX_S): the last setpoint resent by a link while the
  coordinator is silent; past the cap the vehicle is held, not flown on;
- sim_vehicle.kernels (stamped setpoints, sim_vehicle.controller.STAMP_AGE_MAX_S): the simulated
  controller between two setpoints of a 20-50 Hz stream, compiled by numba.

Plain arithmetic on floats or numpy arrays (numba compiles it as it stands), no imports.
"""


def carry(pos, vel, acc, age_s, max_age_s):
    """(pos, vel) after age_s along the feed-forward: p + (v + a t / 2) t and v + a t, where t is
    age_s clipped to [0, max_age_s] (a NaN or negative age: 0, the setpoint as it is).

    pos, vel, acc: floats or arrays of one shape (acc 0 where none is given)."""
    if not age_s > 0.0:
        age = 0.0
    else:
        age = min(age_s, max_age_s)
    return pos + (vel + 0.5 * acc * age) * age, vel + acc * age

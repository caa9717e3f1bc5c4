# The triangle scene inside a geofence: a 32 m ceiling, 60 m from home, and an ENU polygon around
# the flight area. The formation climbs over the ellipsoid (top at 30 m, vertical margin 3 m), so
# its reference rises above the ceiling: the coordinator clamps the setpoints 1 m inside the fence
# (report: one "geofence_clamp" event per vehicle) and `formation run` / `fly` also set each
# vehicle's own fence (PX4 GF_MAX_VER_DIST / GF_MAX_HOR_DIST / GF_ACTION, ArduPilot FENCE_*),
# which holds (or lands, action: land) a vehicle that gets outside anyway.
#
# Signing: add a security section, e.g.  security: {key_file: fleet.key}  with fleet.key (next to
# this file, chmod 600) holding 64 hex characters (openssl rand -hex 32); the coordinator then signs
# everything and the vehicles reject unsigned or wrongly signed traffic. The key is never printed.
name: fenced_triangle
method: apf-cd
param_set: tuned
vehicles:
  count: 3
  spawn: [[0, 4, 0], [4, 4, 0], [4, 0, 0]]
formation:
  shape: triangle
  spacing: 4.0
  edges: all-pairs
target: [30, 30, 30]
obstacles:
  - {type: ellipsoid, center: [15, 15, 0], radii: [5, 5, 30]}
geofence:
  enabled: true
  max_altitude: 32
  max_distance: 60
  polygon: [[-10, -10], [45, -10], [45, 45], [-10, 45]]
  action: hold
rate_hz: 50
dt: 0.01
duration: 40
seed: 0

# Dynamic obstacles: a 30 m tall cylinder crosses the formation's path at 1.5 m/s (waypoints),
# and a dome drifts slowly towards the path near the goal (constant velocity). Both are slower
# than the formation. Shows obstacle poses updated every cycle; the target is no clearance
# violation at any time.
name: moving_obstacle
method: apf-cd
param_set: tuned
vehicles:
  count: 3
  anchor: [0, 0, 0]
formation:
  shape: triangle
  spacing: 4.0
  edges: all-pairs
target: [40, 0, 10]
obstacles:
  # centre path [t s, x, y, z]: from 15 m south of the path to 15 m north over 20 s
  - {type: cylinder, radius: 2.0, height: 30, waypoints: [[0, 20, -15, 0], [20, 20, 15, 0]]}
  - {type: hemisphere, center: [30, 12, 0], radius: 4.0, velocity: [0, -0.4, 0]}
rate_hz: 50
dt: 0.01
duration: 50
seed: 0

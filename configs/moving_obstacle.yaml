# Dynamic obstacles, both slower than the formation: a 30 m tall cylinder crosses the straight
# path at 1 m/s, timed to be just south of it when the formation arrives, and a tall ellipsoid
# sweeps from the north across the path near the goal (1 -> 1.2 m/s), passing close beside and then
# behind the formation. Both are defined by centre waypoints and stop at their last one, clear of
# the goal. Shows obstacle poses updated every cycle; the target is no clearance violation.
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
  # centre paths [t s, x, y, z], linear between waypoints
  - {type: cylinder, radius: 2.0, height: 30, waypoints: [[0, 20, -10, 0], [20, 20, 10, 0]]}
  - {type: ellipsoid, radii: [3, 3, 20], waypoints: [[0, 30, 14, 0], [10, 30, 4, 0], [25, 30, -14, 0]]}
rate_hz: 50
dt: 0.01
duration: 50
seed: 0

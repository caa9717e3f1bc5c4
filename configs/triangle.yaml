# The paper's scene (A(0,4,0), B(4,4,0), C(4,0,0) -> T(30,30,30), ellipsoid at (15,15) with
# semi-axes 5, 5, 30) flown with the tuned parameter set: speed and tilt limits on the reference,
# the vertical virtual field, stronger repulsion and stiffer constraints (method.md).
# Shows the method on a real quadrotor's envelope; compare with paper_triangle.yaml, and run with
# --no-constraints for the paper's contrast (formation error grows to metres).
name: triangle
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
rate_hz: 50
dt: 0.01
duration: 60     # s; the flight ends once settled: room for PX4 SIH's drag-limited cruise (settle 33-38 s)
seed: 0

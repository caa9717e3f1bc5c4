# The paper's experiment, exactly as published ("Drone Formation Flight Control Using 3D-APF and
# Constraint Dynamics"): drones A(0,4,0), B(4,4,0), C(4,0,0) fly to T(30,30,30) around the
# ellipsoid (x-15)^2/5^2 + (y-15)^2/5^2 + z^2/30^2 = 1 with the published gains and dt.
# Parameter set `paper`: no reference limits (the paper has none), no vertical field, no vortex.
# Shows what the method does as written; see triangle.yaml for the version that respects a real
# quadrotor's limits.
name: paper_triangle
method: apf-cd
param_set: paper
vehicles:
  count: 3
  spawn: [[0, 4, 0], [4, 4, 0], [4, 0, 0]]     # A, B, C
formation:
  shape: triangle          # the initial geometry: sides 4, 4, 5.657 m
  spacing: 4.0
  edges: all-pairs         # the paper's three constraints
target: [30, 30, 30]
obstacles:
  - {type: ellipsoid, center: [15, 15, 0], radii: [5, 5, 30]}
field: {eps: 1.0, kp: 0.5, m: 2, k: 2, eta: 0.8, ko: 2.0, d_l: 10.0, k_s: 5.0}
constraints: {enabled: true, ks: 10.0, kd: 5.0}
dt: 0.01
rate_hz: 50
duration: 40
seed: 0

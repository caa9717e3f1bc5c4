# One hundred drones in a 10 x 10 grid (4 m pitch, 36 m x 36 m) fly 120 m diagonally and climb
# to 20 m past six obstacles. Shows that the coordinator scales (arrays, sparse constraint
# Jacobian with 3n - 6 = 294 edges) and the separation term in a dense swarm.
name: swarm100
method: apf-cd
param_set: tuned
vehicles:
  count: 100
  anchor: [0, 0, 0]
formation:
  shape: grid
  spacing: 4.0
  edges: auto-rigid
target: [120, 120, 20]
obstacles:
  - {type: cylinder, center: [60, 60, 0], radius: 3.0, height: 50}
  - {type: cylinder, center: [45, 75, 0], radius: 3.0, height: 50}
  - {type: cylinder, center: [75, 45, 0], radius: 3.0, height: 50}
  - {type: ellipsoid, center: [40, 40, 0], radii: [5, 5, 30]}
  - {type: ellipsoid, center: [85, 85, 0], radii: [5, 5, 30]}
  - {type: hemisphere, center: [60, 95, 0], radius: 8.0}
rate_hz: 50
dt: 0.01
duration: 120
seed: 0
sim:
  vehicles_per_process: 25

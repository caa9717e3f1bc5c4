# One hundred drones in a 10 x 10 grid (4 m pitch, 36 m x 36 m) fly 120 m diagonally and climb
# to 25 m over a field of low domes and mounds that a 36 m wide rigid formation cannot pass
# between: it climbs above them (min clearance ~12 m). Shows that the coordinator scales
# (arrays, sparse constraint Jacobian with 3n - 6 = 294 edges) and the separation term in a dense
# swarm; 20 Hz coordinator rate, as a 100-vehicle UDP ground station can hold in real time.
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
target: [120, 120, 25]
obstacles:
  - {type: hemisphere, center: [60, 60, 0], radius: 8.0}
  - {type: hemisphere, center: [40, 80, 0], radius: 6.0}
  - {type: hemisphere, center: [80, 40, 0], radius: 6.0}
  - {type: ellipsoid, center: [35, 35, 0], radii: [6, 6, 10]}
  - {type: ellipsoid, center: [90, 90, 0], radii: [6, 6, 12]}
rate_hz: 20
dt: 0.01
duration: 120
seed: 0
sim:
  vehicles_per_process: 25

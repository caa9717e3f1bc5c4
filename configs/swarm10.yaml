# Ten drones in a 4 x 3 grid (4 m pitch; last row of two) fly 50 m diagonally and climb to 15 m
# through a field of three obstacles. Shows the auto-rigid edge set (3n - 6 = 24 edges) and the
# separation term on a formation wider than the gaps it meets.
name: swarm10
method: apf-cd
param_set: tuned
vehicles:
  count: 10
  anchor: [0, 0, 0]
formation:
  shape: grid
  spacing: 4.0
  edges: auto-rigid
target: [50, 50, 15]
obstacles:
  - {type: ellipsoid, center: [20, 28, 0], radii: [4, 4, 25]}
  - {type: cylinder, center: [35, 22, 0], radius: 2.5, height: 30}
  - {type: hemisphere, center: [28, 12, 0], radius: 5.0}
rate_hz: 50
dt: 0.01
duration: 60
seed: 0

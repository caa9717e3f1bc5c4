# Ten drones in a 4 x 3 grid (4 m pitch; last row of two, 12 m x 8 m) fly 50 m diagonally and
# climb to 15 m: a dome (radius 6 m) sits exactly on the path, a cylinder and a tall ellipsoid
# stand either side of it. Shows the auto-rigid edge set (3n - 6 = 24 edges) on a formation
# wider than the obstacle it meets: it must pass over the dome, not split around it.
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
  - {type: hemisphere, center: [25, 25, 0], radius: 6.0}
  - {type: cylinder, center: [38, 20, 0], radius: 2.0, height: 30}
  - {type: ellipsoid, center: [14, 34, 0], radii: [4, 4, 25]}
rate_hz: 20
dt: 0.01
duration: 60
seed: 0

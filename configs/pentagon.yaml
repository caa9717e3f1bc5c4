# Five drones in a regular pentagon with 5 m sides (the paper's second formation) fly 30 m east
# and climb to 10 m past a tall ellipsoid standing just off their straight line.
# Shows the 3D rigid edge set (3n - 6 = 9 edges; the paper's 2n - 3 = 7 leaves folding modes)
# holding the shape through an avoidance manoeuvre; the paper claims delta sigma < 0.1 m.
name: pentagon
method: apf-cd
param_set: tuned
vehicles:
  count: 5
  anchor: [0, 0, 0]        # spawn = anchor + the pentagon's slots (circumradius 4.25 m)
formation:
  shape: polygon
  spacing: 5.0             # side length
  edges: auto-rigid
target: [30, 0, 10]
obstacles:
  - {type: ellipsoid, center: [15, 1.5, 0], radii: [3, 3, 20]}
rate_hz: 50
dt: 0.01
duration: 40
seed: 0

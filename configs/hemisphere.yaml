# A dome (hemisphere, radius 8 m, top at 8 m) exactly on the diagonal path of the paper's
# triangle, with the goal at 5 m altitude - below the dome's top, so plain attraction would never
# lift the formation over it and the mirror-symmetric approach stalls horizontally.
# Shows the vertical virtual field: the formation climbs over the dome (top + margin) and descends
# to its goal instead of stalling in front of it.
name: hemisphere
method: apf-cd
param_set: tuned
vehicles:
  count: 3
  spawn: [[0, 4, 0], [4, 4, 0], [4, 0, 0]]
formation:
  shape: triangle
  spacing: 4.0
  edges: all-pairs
target: [30, 30, 5]
obstacles:
  - {type: hemisphere, center: [15, 15, 0], radius: 8.0}
rate_hz: 50
dt: 0.01
duration: 40
seed: 0

# A dome (hemisphere, radius 6 m) exactly on the diagonal path of the paper's triangle to a goal
# at 12 m altitude. Shows the vertical virtual field: the formation can climb over an obstacle
# whose top (6 m) is below its goal altitude instead of stalling in front of it.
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
target: [30, 30, 12]
obstacles:
  - {type: hemisphere, center: [15, 15, 0], radius: 6.0}
rate_hz: 50
dt: 0.01
duration: 40
seed: 0

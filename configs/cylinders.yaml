# The local-minimum test: a 40 m tall cylinder stands exactly on the straight line from the
# formation's start to its goal (mirror-symmetric, too tall to climb over in time), with two
# offset cylinders either side. The paper's field stalls here for good; the coordinator must
# detect the stall and escape deterministically (no reliance on rounding noise).
name: cylinders
method: apf-cd
param_set: tuned
vehicles:
  count: 3
  anchor: [0, 0, 0]        # formation centroid at the origin; start-goal line is the x axis
formation:
  shape: triangle
  spacing: 4.0
  edges: all-pairs
target: [40, 0, 10]
obstacles:
  - {type: cylinder, center: [20, 0, 0], radius: 2.0, height: 40}     # on the line
  - {type: cylinder, center: [12, 8, 0], radius: 1.5, height: 30}
  - {type: cylinder, center: [28, -8, 0], radius: 1.5, height: 30}
rate_hz: 50
dt: 0.01
duration: 60
seed: 0

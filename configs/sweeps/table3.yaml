# The paper's Table 3 comparison as a sweep: the four methods on the triangle, in still air, in a
# 3 m/s east wind, in 1.5 m/s gusts (each vehicle its own gust process) and in both; 30 seeds each
# (4 methods x 4 conditions x 30 = 480 runs).
#   formation sweep configs/sweeps/table3.yaml --out out/table3
base: ../triangle.yaml
samples: 30
seed: 0
fixed:
  duration: 40
grid:
  method: [apf-cd, leader-follower, virtual-structure, behavior]
  sim.wind: [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
  sim.gust_std: [0.0, 1.5]

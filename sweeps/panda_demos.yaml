# Expert demos for the paper's K = 2, 4, 8 task sets on the MuJoCo Panda suite: one demo cell
# per task (the first 8 tasks), each collected once and shared by every task set.
# `profile: smoke` collects 4 demos per task with 512-point clouds from 48 px cameras;
# `paper` (the suite's default) is PointFlowMatch's: 100 demos, 4096 points, 128 px cameras;
# `cpu` collects the cpu profile's demos (256 points from 64 px), the ones Table I uses.
name: panda_demos
suite: panda
profile: paper
k: [2, 4, 8]
settings:
  demo_seed: 0

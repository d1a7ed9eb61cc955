# PointFlowMatch experts on the paper's 8 Panda tasks (one per task), each trained on its
# task's 100 demos (+ 10 validation) and evaluated on 100 episodes of the evaluation seed
# stream. `profile: cpu` is sized for a 2-core CPU (README: what it gives up against
# `paper`); `profile: paper` is PointFlowMatch's own sizes (a GPU's work).
name: panda_experts
suite: panda
profile: cpu
k: [8]
methods: [expert]
seeds: [0]

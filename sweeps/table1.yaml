# Table I of the paper on the Panda suite: the 8 tasks' PointFlowMatch experts, and the
# multi-task students of every method distilled from them (naive, knowledge amalgamation,
# target-distribution distillation, velocity-field distillation at lambda = 0.5), each
# evaluated on 100 episodes per task. `profile: cpu` is sized for a 2-core CPU (README);
# `profile: paper` is PointFlowMatch's own sizes.
name: table1
suite: panda
profile: cpu
k: [8]
methods: [expert, naive, amalgamation, target, velocity]
lambda: [0.5]
# Training seed 0 at the matched budget (issue 34: each student trains the sum of its
# experts' budgets); seed 1 joins it as `seeds: [0, 1]` in the same archive once seed 0 is
# committed (results/table1/README.md says what has been run).
seeds: [0]

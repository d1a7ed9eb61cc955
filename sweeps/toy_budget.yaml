# Does distillation pay off under a small training budget? The toy at 300 and 600 steps
# (experts and students alike), naive against target and velocity distillation.
name: toy_budget
description: The toy under small step budgets.
suite: toy
methods: [naive, target, velocity]
lambda: [0.5, 1]
seeds: [0, 1, 2]
grid:
  steps: [300, 600]

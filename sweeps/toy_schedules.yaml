# Beyond the paper (its "future work"): a time-dependent distillation weight lambda(t)
# that favours the experts early in the flow and the data late, against the constant
# lambda = 0.5 of Eq. 6, on the paper's toy.
name: toy_schedules
description: lambda(t) schedules on the toy, against constant lambda and naive.
suite: toy
methods: [naive, velocity]
lambda: [0.5]
lambda_schedules:
  - {kind: linear, start: 1.0, end: 0.0}
  - {kind: cosine, start: 1.0, end: 0.0}
  - {kind: step, before: 1.0, after: 0.0, at: 0.5}
seeds: [0, 1, 2]

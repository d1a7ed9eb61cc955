# The paper's future work on the Panda suite: a time-dependent distillation weight
# lambda(t) that favours the experts' velocity early in the flow (t near 0) and the
# demos late, against the constant lambda = 0.5 of Eq. 6 and the naive student, on the
# paper's 8 tasks. Experts, naive and lambda = 0.5 are Table I's cells (copied from
# results/table1 when it has them). Two training seeds, as Table I.
name: lambda_schedule
suite: panda
profile: cpu
k: [8]
methods: [expert, naive, velocity]
lambda: [0.5]
lambda_schedules:
  - {kind: linear, start: 1.0, end: 0.0}
  - {kind: cosine, start: 1.0, end: 0.0}
seeds: [0, 1]

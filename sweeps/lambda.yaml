# Table II of the paper on the Panda suite: velocity-field distillation (Eq. 6) on the
# paper's 8 tasks at lambda in {0, 0.25, 0.5, 0.75, 1}, beside the single-task experts'
# average. lambda = 0 is Eq. 4 on the pooled demos, i.e. the naive student: it is planned
# as the naive cell. The experts, the naive cell and the lambda = 0.5 student are the same
# cells as Table I's (sweeps/table1.yaml), so after a Table I run this one copies them
# from results/table1 and trains only the three new students (`plan` shows it).
name: lambda
suite: panda
profile: cpu
k: [8]
methods: [expert, velocity]
lambda: [0, 0.25, 0.5, 0.75, 1]
seeds: [0]

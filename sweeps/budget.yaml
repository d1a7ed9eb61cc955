# The budget question (issue 34), a result the paper does not have: does distillation pay
# off when a student trains on less than its experts' summed budget? The first K = 2 and
# K = 4 tasks (Table I's first tasks: their experts are Table I's cells), the naive student
# and both distillation students (target, velocity at lambda = 0.5), each at 1/8, 1/4, 1/2
# and 1 times the matched budget (`budget`: a student of K tasks trains budget x K x 5000
# steps at the cpu profile, its warm-up scaled alike). The report's budget.md and
# budget_k*.png give the task average by budget and each student against the naive one of
# the same budget on the same episodes.
name: budget
suite: panda
profile: cpu
k: [2, 4]
methods: [expert, naive, target, velocity]
lambda: [0.5]
seeds: [0]
grid:
  budget: [0.125, 0.25, 0.5, 1.0]

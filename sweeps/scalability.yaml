# The paper's scalability ablation (Fig. 3) on the Panda suite: the naive student and both
# distillation students (target, velocity at lambda = 0.5) on the first K tasks of the
# suite for K in {2, 4, 8, 16}, against the average of the same K single-task experts; the
# larger student (a U-Net `student_scale` times wider) at K = 16 only, as the paper has it
# (`exclude:` drops student_scale 2 at the other sizes). Experts do not read
# `student_scale` and are shared. K = 8 is Table I's task set: its experts and students are
# Table I's cells, and K = 2 and 4 at the matched budget are the budget study's.
name: scalability
suite: panda
profile: cpu
k: [2, 4, 8, 16]
methods: [expert, naive, target, velocity]
lambda: [0.5]
seeds: [0]
grid:
  student_scale: [1, 2]
exclude:
  - {student_scale: 2, k: [2, 4, 8]}

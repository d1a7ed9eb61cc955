# The paper's scalability ablation (Fig. 3) on the Panda suite: the naive student and both
# distillation students (target, velocity at lambda = 0.5) on the first K tasks of the
# suite for K in {2, 4, 8, 16}, against the average of the same K single-task experts; the
# larger student (a U-Net `student_scale` times wider) is the grid's second point. The
# grid applies to every K (the paper shows the larger student at K = 16 only), so the
# figure has stars at each K; experts do not read `student_scale` and are shared. K = 8
# is Table I's task set: its experts and students are Table I's cells.
name: scalability
suite: panda
profile: cpu
k: [2, 4, 8, 16]
methods: [expert, naive, target, velocity]
lambda: [0.5]
seeds: [0]
grid:
  student_scale: [1, 2]

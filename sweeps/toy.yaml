# The paper's toy experiment (Section IV-A, Fig. "Toy 1D example"):
# p0 = N(0, 1); task A = N(-5, 0.2), task B = N(5, 0.2); every method; the lambda
# sensitivity sweep of Table II; three seeds.
name: toy
description: The paper's 1-D toy, all methods, lambda in {0, 0.25, 0.5, 0.75, 1}, 3 seeds.
suite: toy
profile: default
tasks:
  - {name: a, mu: -5.0, sigma: 0.2}
  - {name: b, mu: 5.0, sigma: 0.2}
methods: [expert, naive, amalgamation, target, velocity]
lambda: [0, 0.25, 0.5, 0.75, 1]
seeds: [0, 1, 2]

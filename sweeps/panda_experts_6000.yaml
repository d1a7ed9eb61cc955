# The experts of sweeps/panda_experts.yaml at twice the cpu profile's training steps (6000
# instead of 3000), everything else the same (demos, seeds, evaluation episodes): the probe
# that measures how far the cpu profile's experts are limited by their training budget
# (README, "Experts at the cpu profile"). It shares the demo cells with every cpu-profile
# sweep; its experts are its own (their `steps` differ).
name: panda_experts_6000
suite: panda
profile: cpu
k: [8]
methods: [expert]
seeds: [0]
settings: {steps: 6000}

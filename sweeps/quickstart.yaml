# A few seconds: the paper's toy (two 1-D Gaussian tasks) at the smoke profile,
# one seed, every method, lambda in {0, 0.5, 1}.
name: quickstart
description: Smoke-sized toy sweep to check an installation.
suite: toy
profile: smoke
methods: [expert, naive, amalgamation, target, velocity]
lambda: [0, 0.5, 1]
seeds: [0]

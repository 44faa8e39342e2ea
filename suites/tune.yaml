# Inference options chosen on validation seeds: benchmarks/tune.py suites/tune.yaml.
# The defaults in code (suite/schema.py Method, compose/config.py) cite its output,
# docs/tuning/tune.json. Two multi-object tasks, where composition matters most.
name: tune
description: >-
  The inference-option grid (eta and mcmc_steps of flow + MCMC, the Euler steps of flow
  composition, of the ensemble and of a single stream, particles of particle weighting)
  on validation seeds.
tasks: [PickCube, StackCube]
demos: [10]
seeds: [0]
methods:
  - grid:
      eta: [0.003, 0.01, 0.03, 0.1]
      mcmc_steps: [1, 3]
      steps: [5, 10]
    composer: mcmc
    weighting: exponential
  - grid:
      steps: [5, 10, 20]
    composer: flow
    weighting: exponential
  - grid:
      particles: [4, 8, 16]
    composer: flow
    weighting: particle_2d
  # The Euler steps are one default for every method: the ensemble and a single stream too.
  - grid:
      steps: [5, 10]
    composer: ensemble
    weighting: exponential
  - grid:
      steps: [5, 10]
    baseline: object_frame
eval:
  episodes: 20
  split: val

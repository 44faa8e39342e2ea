# The corrector's step factor, eta, chosen on validation seeds: benchmarks/tune.py
# suites/tune_corrector.yaml writes docs/tuning/tune_corrector.json, which ETA in
# compose/config.py cites. mcmc_steps and steps stay at their values from suites/tune.yaml.
# Four multi-object tasks: two whose goals tolerate centimetres, two that need millimetres.
name: tune_corrector
description: >-
  The corrector's step factor (eta) of flow + MCMC, exponential schedule, on four
  multi-object tasks, scored on success once and at the end, on validation seeds.
tasks: [PickCube, StackCube, PegInsertionSide, PlugCharger]
demos: [10]
seeds: [0]
methods:
  - grid:
      eta: [0.003, 0.01, 0.03]
    composer: mcmc
    weighting: exponential
eval:
  episodes: 20
  split: val

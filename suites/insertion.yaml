# Why MSG trails the object-frame baseline on the insertion tasks of the main suite:
# the weighting of the source and target streams, and the corrector's step size, on
# validation seeds, with the main suite's seed-0 streams (the same keys: nothing new to
# train). Read beside benchmarks/stream_errors.py, which gives each stream's chunk error
# against skill progress.
name: insertion
description: >-
  PegInsertionSide and PlugCharger, 10 demos, the main suite's seed-0 streams: MSG flow
  composition under each progress schedule and the learned weightings, and flow + MCMC
  at three step sizes, against the object-frame baseline, on validation seeds.
tasks: [PegInsertionSide, PlugCharger]
demos: [10]
seeds: [0]
methods:
  - {baseline: object_frame, name: object frame}
  - grid:
      weighting: [exponential, linear, threshold, logvar_6d, particle_6d]
    composer: flow
  - grid:
      eta: [0.003, 0.01, 0.03]
    composer: mcmc
    weighting: exponential
eval:
  episodes: 30
  split: val
traces:
  episodes: 1

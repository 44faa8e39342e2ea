# Why MSG is below the object-frame baseline on PegInsertionSide (the main suite): the
# weighting of the source (peg) and target (hole) streams, on validation seeds, with the
# main suite's streams (same keys: nothing new to train). Read beside
# benchmarks/stream_errors.py, which gives each stream's chunk error against progress.
name: weighting_peg
description: >-
  PegInsertionSide, 10 demos, the main suite's seed-0 streams: MSG flow composition under
  each progress schedule and the learned weightings, against the object-frame baseline,
  on validation seeds.
tasks: [PegInsertionSide]
demos: [10]
seeds: [0]
methods:
  - {baseline: object_frame, name: object frame}
  - grid:
      weighting: [exponential, linear, threshold, logvar_6d, particle_6d]
    composer: flow
eval:
  episodes: 30
  split: val
traces:
  episodes: 1

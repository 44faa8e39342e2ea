# The paper's Fig. 7: success against the number of demos. The training budget is a
# fixed number of epochs over each stream's samples, the same for every demo count. 860
# epochs: Tab. I's 2000 steps at 10 demos (PickCube: 298 samples a skill), about 1000 at
# 5 and 10000 at 50. 200 epochs (232 to 255 steps at 5 demos) left every method at 0 of 30
# on PickCube at 5 demos, and at 5 demos StackCube's object frame gains from 500 to 1000
# steps (docs/tuning.md, "The data-scaling budget"). The report draws the figure and
# states the paper's two claims with paired intervals: MSG with 5 demos against the
# global frame with 50, and MSG's gap to the object frame at each count.
name: scaling
description: >-
  Fig. 7: 5 to 50 demos on PickCube, StackCube and PegInsertionSide, 2 training seeds;
  global frame, object frame, MSG ensemble, flow and flow + MCMC; 860 epochs for every
  demo count.
tasks: [PickCube, StackCube, PegInsertionSide]
demos: [5, 10, 20, 50]
seeds: [0, 1]
methods:
  - {baseline: global, name: global frame}
  - {baseline: object_frame, name: object frame}
  - {composer: ensemble, weighting: exponential, name: MSG ensemble}
  - {composer: flow, weighting: exponential, name: MSG flow}
  - {composer: mcmc, weighting: exponential, name: MSG flow MCMC}
train:
  epochs: 860
eval:
  episodes: 30

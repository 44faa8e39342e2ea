# The paper's Fig. 7: success against the number of demos. The training budget is a
# fixed number of epochs over each stream's samples, the same for every demo count
# (200 epochs: about 1000 steps at 10 demos, about 5000 at 50). The report draws the
# figure and states the paper's two claims with paired intervals: MSG with 5 demos
# against the global frame with 50, and MSG's gap to the object frame at each count.
name: scaling
description: >-
  Fig. 7: 5 to 50 demos on PickCube, StackCube and PegInsertionSide, 2 training seeds;
  global frame, object frame, MSG ensemble, flow and flow + MCMC; 200 epochs for every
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
  epochs: 200
eval:
  episodes: 30

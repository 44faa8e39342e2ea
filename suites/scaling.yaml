# The paper's Fig. 7: success against the number of demos. The training budget is a
# fixed number of epochs over each stream's samples, the same for every demo count.
name: scaling
description: >-
  Fig. 7: 5 to 100 demos on PegInsertionSide and StackCube; global frame, object frame,
  MSG ensemble and MSG flow MCMC; a fixed epoch budget for every demo count.
tasks: [PegInsertionSide, StackCube]
demos: [5, 10, 20, 50, 100]
seeds: [0, 1, 2]
methods:
  - {baseline: global, name: global frame}
  - {baseline: object_frame, name: object frame}
  - {composer: ensemble, weighting: exponential, name: MSG ensemble}
  - {composer: mcmc, weighting: exponential, name: MSG flow MCMC}
train:
  epochs: 200
eval:
  episodes: 30

# The paper's Tab. I: every task, 10 demos, 3 seeds; the single-frame baselines against
# MSG ensemble, flow composition and flow + MCMC, all with the exponential schedule.
name: main
description: >-
  Tab. I: all tasks, 10 demos, 3 training seeds, 30 evaluation episodes a cell; baselines
  (end-effector frame, object frame, ACPL, global frame) and MSG (ensemble, flow, MCMC;
  exponential schedule).
tasks: [OpenDrawer, TurnTap, LiftPegUpright, PushCube, PullCube, PickCube, StackCube,
        PegInsertionSide, PlugCharger, PlaceSphere, StackPyramid]
demos: [10]
seeds: [0, 1, 2]
methods:
  - {baseline: start_frame, name: end-effector frame}
  - {baseline: object_frame, name: object frame}
  - {baseline: acpl, name: ACPL}
  - {baseline: global, name: global frame}
  - {composer: ensemble, weighting: exponential, name: MSG ensemble}
  - {composer: flow, weighting: exponential, name: MSG flow}
  - {composer: mcmc, weighting: exponential, name: MSG flow MCMC}
eval:
  episodes: 30
traces:
  episodes: 1

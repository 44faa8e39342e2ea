# Tab. I at the calibrated variation levels (docs/tuning/variation.json, chosen on the
# object-frame baseline alone, on validation seeds): StackCube at `wide`, the other tasks at
# `default`; OpenDrawer and TurnTap have no level in the band (every level above 0.70), so
# they stay at `default`. The methods are those of suites/main.yaml.
name: main_calibrated
description: >-
  Tab. I at the calibrated variation levels: six tasks (StackCube@wide), 10 demos, 3 training
  seeds, 30 evaluation episodes a cell; baselines (end-effector frame, object frame, ACPL,
  global frame) and MSG (ensemble, flow, MCMC; exponential schedule); planner demos.
tasks: [OpenDrawer, TurnTap, PickCube, StackCube@wide, PegInsertionSide, PlugCharger]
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

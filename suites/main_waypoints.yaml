# suites/main_calibrated.yaml in the waypoint demo style (docs/tasks.md, "Demo styles"):
# the same tasks, levels, seeds and methods; after each grasp the expert first lifts the
# object on a pose attached to it, as RLBench's task waypoints do. OpenDrawer and TurnTap
# have no grasped object to lift: their demos, streams and cells are the planner table's.
name: main_waypoints
description: >-
  Tab. I at the calibrated variation levels: six tasks (StackCube@wide), 10 demos, 3 training
  seeds, 30 evaluation episodes a cell; baselines (end-effector frame, object frame, ACPL,
  global frame) and MSG (ensemble, flow, MCMC; exponential schedule); waypoint demos (a lift
  attached to the grasped object after each grasp; tasks without one keep the planner's).
tasks: [OpenDrawer, TurnTap, PickCube, StackCube@wide, PegInsertionSide, PlugCharger]
demos: [10]
seeds: [0, 1, 2]
demo_style: waypoints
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

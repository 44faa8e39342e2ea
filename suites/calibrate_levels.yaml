# Variation levels (msgbench/tasks/levels.py): the object-frame baseline alone at the levels
# of the six tasks of Tab. I, on validation seeds. A level applies to the demos and to the
# evaluation. `python benchmarks/calibrate_levels.py` then picks per task the first level whose
# object-frame success lies in [0.3, 0.7] and writes docs/tuning/variation.json; with --next
# it prints the run of only the levels the rule still needs (run it, then --next again).
name: calibrate_levels
description: >-
  Variation levels: the object-frame baseline alone, 10 demos, 1 training seed, 30 validation
  episodes a cell, the levels of OpenDrawer, TurnTap, PickCube, StackCube, PegInsertionSide and
  PlugCharger; benchmarks/calibrate_levels.py picks each task's level.
tasks:
  - OpenDrawer                  # PickCube@wide is short for {name: PickCube, level: wide}
  - OpenDrawer@wide
  - TurnTap
  - TurnTap@wide
  - TurnTap@wider
  - PickCube
  - PickCube@wide
  - PickCube@wider
  - StackCube
  - StackCube@wide
  - PegInsertionSide
  - PegInsertionSide@wide
  - PegInsertionSide@wider
  - PlugCharger
  - PlugCharger@wide
  - PlugCharger@wider
demos: [10]
seeds: [0]  # one seed a level: a cell of 30 episodes (about 4 minutes of training a skill)
methods:
  - {baseline: object_frame, name: object frame}
eval:
  episodes: 30
  split: val

# The README's main job: a small real run on 2 cores in under 10 minutes after set-up.
# Two tasks, 5 demos, short training, 10 episodes a cell, traces of the first 2 episodes.
name: smoke
description: >-
  Smoke run: PickCube and StackCube, 5 demos, short training (800 steps a stream of a (32, 64) UNet; full runs
  use 2000 steps of a (64, 128) one); a baseline,
  the MSG ensemble with the exponential schedule, and logvar and particle weightings.
tasks: [PickCube, StackCube]
demos: [5]
seeds: [0]
methods:
  - object_frame
  - msg:ensemble:exponential
  - msg:ensemble:logvar_2d
  - {composer: ensemble, weighting: particle_2d, particles: 8}
train:
  steps: 800
model:
  down_dims: [32, 64]  # half the default net's time a step: the smoke run stays under 10 minutes
eval:
  episodes: 10
traces:
  episodes: 2

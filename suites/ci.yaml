# The whole pipeline at its smallest real size (about 3 minutes on 2 cores): real demos,
# real training (tiny), real ManiSkill episodes (capped), real Ray, a Rerun trace.
name: ci
description: every stage for real, at the smallest size; the CI end-to-end test runs it
tasks: [PickCube]
demos: [3]
seeds: [0]
methods:
  - object_frame
  - msg:ensemble:exponential
  - msg:flow:logvar_2d
  - {composer: ensemble, weighting: particle_2d, particles: 4}
train:
  steps: 40
  batch: 64
model:
  down_dims: [32, 64]  # the smallest net that trains in the test's budget
eval:
  episodes: 2
  max_steps: 24
traces:
  episodes: 1

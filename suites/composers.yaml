# Tab. II on one calibrated task: every composer x weighting (24 variants), 3 seeds.
# PickCube is at its calibrated level (`default`: the object frame's validation success
# 0.67, inside the band, docs/tuning/variation.json) and has the shortest episodes of the
# tasks in the band. Its streams are those of suites/main_calibrated.yaml (the same demos,
# network and training), so after that table this suite only evaluates.
name: composers
description: >-
  Tab. II on PickCube (its calibrated level): every composer (ensemble, flow, flow + MCMC) x
  weighting (constant, threshold, linear, exponential, logvar 6D/2D, particle 6D/2D), 10 demos,
  3 training seeds, 30 evaluation episodes a cell.
tasks: [PickCube]
demos: [10]
seeds: [0, 1, 2]
methods:
  - grid:
      composer: [ensemble, flow, mcmc]
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d, particle_6d, particle_2d]
eval:
  episodes: 30

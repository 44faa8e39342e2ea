# The paper's Tab. II (composer x weighting) and Tab. III (ablations). Every method
# reuses the same trained streams except the prior and conditioning ablations, which
# change what is trained.
name: ablation
description: >-
  Tab. II and III: every composer x weighting, plus the prior, sample-matching,
  conditioning and MCMC-matched-steps ablations, on two single-object and three
  multi-object tasks.
tasks: [OpenDrawer, TurnTap, PickCube, StackCube, PegInsertionSide]
demos: [10]
seeds: [0, 1, 2]
methods:
  # Tab. II: 3 composers x 8 weightings = 24 variants on the same streams
  - grid:
      composer: [ensemble, flow, mcmc]
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d, particle_6d, particle_2d]
  # Tab. III, under flow composition and under flow + MCMC
  - grid:
      composer: [flow, mcmc]
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d]
    prior: standard               # w/o custom prior
  - grid:
      composer: [flow, mcmc]
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d]
    condition: false              # w/o conditioning
  - grid:
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d]
    composer: flow
    sample_matching: false        # w/o sample matching
  - grid:
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d]
    composer: mcmc_matched_steps  # flow with MCMC's number of network evaluations
  - grid:
      weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d]
    composer: mcmc
    prior: mixture                # with mixture prior (its MCMC score is an approximation)
eval:
  episodes: 30

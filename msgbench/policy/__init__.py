"""Stream policies: flow-matching models, priors, training, save/load, baselines."""

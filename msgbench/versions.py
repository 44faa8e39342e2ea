"""The versions of the code behind each stage's artefacts; every cache key holds its own.

Bump a constant when a change to the code it names changes what that stage produces
(not for refactors, speed-ups or comments that leave results bit-identical). A bump
redoes exactly the work that depends on it, because the keys chain: a demo set's key
holds ``DEMO_VERSION``; a stream's key holds ``TRAIN_VERSION`` and its demo set's key;
a cell's key holds ``EVAL_VERSION`` and its streams' keys. So a new ``DEMO_VERSION``
re-records, retrains and re-evaluates; a new ``TRAIN_VERSION`` retrains and re-evaluates;
a new ``EVAL_VERSION`` only re-evaluates.

Key functions read these as ``versions.X`` at call time (never ``from ... import X``),
so one place decides and tests can bump a version for a moment.
"""

# Recording demos: tasks/ (experts, motion, env, task specs, recording.py), data/demos.py. Each task
# also has its own ``expert_version`` (in its TaskSpec) for a change to one expert alone.
DEMO_VERSION = 1

# Training a stream: data/dataset.py and skills.py, policy/ (stream, network, flow, priors,
# units, variance, train, checkpoint contents).
TRAIN_VERSION = 2  # 2: logvar targets per aligned time step across demos (was: pooled in progress bins)

# Evaluating a cell: compose/ (solvers, both backends, scores, weightings, batched evaluation),
# policy/single.py and api.py, the float64 forward of policy/network.py's Conv1d, tasks/rollout.py,
# env.py and scene_variants.py, perception/, run/stages.py's
# run_cell_job and build_policy. Bump it whenever a change to composition, rollout or
# evaluation code changes any result (success, steps, episode rows), batched evaluation
# included: cells are reused by key, so an unbumped change would be reported as if it
# had been measured.
# 1: batched evaluation (float64 streams, per-episode random streams); 2: episodes run to
# their step budget by default, recording success at the end as well as success once;
# 3: float64 convolutions as one matrix product (policy calls about 2x faster; the networks'
# outputs change by about 1e-15, which contact physics may grow)
EVAL_VERSION = 3


def all_versions() -> dict[str, int]:
    return dict(demo=DEMO_VERSION, train=TRAIN_VERSION, eval=EVAL_VERSION)

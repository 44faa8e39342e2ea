"""The small stream sets the tests train, through the ``trained_streams`` fixture of
tests/conftest.py: a stream of a set is trained once per test run (for all its workers,
tests/made_once.py) when a test first needs it, and copied into the session's cache.

A set is one stream config and training config, on a task's first ``n_demos`` expert demos
(seeds 0, 1, ...: for PickCube and 3, the session's ``pick_demos``). Modules whose streams
need not differ share a set instead of training their own at a slightly different budget.
"""

from __future__ import annotations

import dataclasses

from msgbench.policy.network import NetConfig
from msgbench.policy.priors import PriorConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig


@dataclasses.dataclass(frozen=True)
class StreamSet:
    cfg: StreamConfig
    train: TrainConfig
    task: str = "PickCube"
    n_demos: int = 3


# The default network (UNet 64-128) at 300 steps, for test_policy_real's checks that a
# trained stream reproduces its demos: at 300 steps the mean position error at the training
# states is 1.2 cm (2 cm allowed) and 8x that of an untrained stream (3x asked); at 150
# steps it is 4.6 cm and 2x.
UNET = StreamSet(StreamConfig(), TrainConfig(steps=300, batch=64))

# The smallest UNet the suites use (32-64) at suites/ci.yaml's 40 steps: test_batched_eval's
# episodes alone and in batches run on it (its convolutions are what depends on the batch;
# its checks compare an episode with itself, so they need real streams, not good ones), and
# test_policy_real's rollout, which checks that the policy's chunks are executed.
SMALL_UNET = StreamSet(StreamConfig(net=NetConfig(down_dims=(32, 64))), TrainConfig(steps=40, batch=64))

# Tiny MLPs, 200 steps: streams that only need to be real trained streams (test_viz's
# traces and viewers).
MLP = StreamSet(StreamConfig(net=NetConfig(kind="mlp", hidden=64, layers=2), logvar_dims=2),
                TrainConfig(steps=200, batch=64))

# The same with the mixture prior (test_compose_mixture).
MLP_MIXTURE = dataclasses.replace(MLP, cfg=dataclasses.replace(MLP.cfg, prior=PriorConfig("mixture")))


class TrainedStreams:
    """The streams of one set: each trained at its first request in the test run, then
    loaded from the session's cache ``root`` for every request (a module may move its
    copies to another dtype)."""

    def __init__(self, stream_set: StreamSet, root, made_once):
        from msgbench.tasks.registry import get_task

        self.stream_set, self.root, self.made_once = stream_set, root, made_once
        self.spec = get_task(stream_set.task)
        self.demos = made_once.demos(self.spec, stream_set.n_demos, 0, into=root)

    def path(self, choice):
        """The checkpoint of a StreamChoice in the session's cache, trained now if no
        worker has yet."""
        return self.made_once.stream(self.demos, choice, self.stream_set.cfg, self.stream_set.train, into=self.root)

    def streams(self, choices) -> list:
        """The streams of these StreamChoices (e.g. a baseline's, one per skill)."""
        from msgbench.policy.checkpoint import load_stream

        return [load_stream(self.path(c)) for c in choices]

    def skills(self) -> list[list]:
        """Every skill's MSG streams, source first."""
        from msgbench.policy.baselines import msg_streams

        return [self.streams(skill) for skill in msg_streams(self.spec)]

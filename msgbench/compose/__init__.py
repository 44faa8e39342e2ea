"""Inference-time composition of streams: composers (ensemble, flow, flow+MCMC) and weightings.

See ``composers`` (what is sampled), ``weights`` (schedules, logvar, particle) and
``streams`` (the world-frame view of one stream that every composer works on). The maths
is written twice: ``reference`` plainly, ``fused`` fast (``kernels``: quaternion ops for
the hot loops; ``batched``: how the F networks are evaluated); the tests hold them equal.
"""

from msgbench.compose.composers import (
    COMPOSERS,
    ComposeConfig,
    ComposeResult,
    compose,
    endpoint_estimates,
    stream_scores,
    weighted_state_mean,
)
from msgbench.compose.streams import (
    FieldOut,
    FrameStream,
    GaussianPrior,
    MixturePrior,
    StreamEval,
    from_stream_model,
)
from msgbench.compose.weights import (
    SCHEDULES,
    WEIGHTINGS,
    Weighting,
    WeightInputs,
    expand_weights,
    logvar_weights,
    make_weighting,
    particle_variance,
    particle_weights,
    schedule,
)

__all__ = [
    "COMPOSERS", "SCHEDULES", "WEIGHTINGS", "ComposeConfig", "ComposeResult", "FieldOut", "FrameStream",
    "GaussianPrior", "MixturePrior", "StreamEval", "WeightInputs", "Weighting", "compose", "endpoint_estimates",
    "expand_weights", "from_stream_model", "logvar_weights", "make_weighting", "particle_variance",
    "particle_weights", "schedule", "stream_scores", "weighted_state_mean",
]

"""Inference-time composition of streams: composers (ensemble, flow, flow+MCMC) and weightings.

See ``composers`` (what is sampled), ``weights`` (schedules, logvar, particle) and
``streams`` (the world-frame view of one stream that every composer works on, with its
``priors``). The control flow of every composer is written once in ``solvers``, with the
``scores`` and the final ``mean``, over a backend (``backend``): ``reference`` (each
stream through ``msgbench.geometry``) or ``fused`` (batched frame maps and ``kernels``:
quaternion ops for the hot loops); ``batched`` picks how the F networks are evaluated.
The tests hold the two backends equal.
"""

from msgbench.compose.composers import (
    COMPOSERS,
    ComposeConfig,
    ComposeResult,
    compose,
    weighted_state_mean,
)
from msgbench.compose.priors import GaussianPrior, MixturePrior
from msgbench.compose.streams import FieldOut, FrameStream, StreamEval, from_stream_model
from msgbench.compose.weights import (
    SCHEDULES,
    WEIGHTINGS,
    Weighting,
    WeightInputs,
    logvar_weights,
    make_weighting,
    particle_variance,
    particle_weights,
    schedule,
    to_velocity_dims,
)

__all__ = [
    "COMPOSERS", "SCHEDULES", "WEIGHTINGS", "ComposeConfig", "ComposeResult", "FieldOut", "FrameStream",
    "GaussianPrior", "MixturePrior", "StreamEval", "WeightInputs", "Weighting", "compose", "from_stream_model",
    "logvar_weights", "make_weighting", "particle_variance", "particle_weights", "schedule", "to_velocity_dims",
    "weighted_state_mean",
]

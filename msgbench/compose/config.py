"""What to compose and what comes back: :class:`ComposeConfig` and :class:`ComposeResult`,
and :data:`COMPOSER_RULES`, what the rest of msgbench knows of each composer.

ComposeConfig is THE place of every composition option's default: a suite's method builds
one (``suite.schema.Method.compose_config``), MSGPolicy takes it as one object, and the
composers read it. COMPOSER_RULES is THE place of each composer's rules: the options it
reads (the suite schema and the cell keys), its default steps, its loop (the solver), its
cost class (``run.rates``), its name in tables and the method an ablation of it is
measured against (``report``).
"""

from __future__ import annotations

import dataclasses

import torch

from msgbench.compose.weights import WEIGHTINGS
from msgbench.policy.flow import STEPS

# The inference defaults are the best points of benchmarks/tune.py on validation seeds
# (docs/tuning/tune.json: PickCube and StackCube, 20 episodes each; every point is there;
# eta: docs/tuning/tune_corrector.json, four tasks, scored on success once and at the end).
DEFAULT_PARTICLES = 8  # K under a particle weighting that does not say: best of 4, 8, 16
CORRECTOR_STEPS = 10  # Euler steps under the corrector: best of 5, 10 jointly with mcmc_steps and eta
MCMC_STEPS = 1  # corrector steps per flow time: best of 1, 3
# corrector step factor: best of 0.003, 0.01, 0.03 (0.03 jitters the chunks and loses success
# at the end; 0.1 fails at 10 steps, tune.json)
ETA = 0.003


CORRECTOR_OPTIONS = ("mcmc_steps", "eta")  # options only some composers read


@dataclasses.dataclass(frozen=True)
class ComposerRule:
    """One composer's rules.

    Attributes:
        title: its name in tables.
        reads: which of :data:`CORRECTOR_OPTIONS` it reads (the others are unused: a change
            of their defaults keeps its cells' keys).
        steps: Euler steps where a method does not say.
        loop: "ensemble" (each stream integrates alone) or "flow" (one composed state).
        corrector: M annealed Langevin corrector steps at every flow time.
        matched_steps: flow with steps x (M + 1) Euler steps, the corrector's count of
            network evaluations (the paper's "MCMC-matched steps" ablation).
        ablation_base: the composer an ablation of it is measured against.
    """

    title: str
    reads: tuple[str, ...]
    steps: int
    loop: str
    corrector: bool = False
    matched_steps: bool = False
    ablation_base: str | None = None

    def flow_steps(self, steps: int, mcmc_steps: int) -> int:
        """Euler steps the loop integrates."""
        return steps * (mcmc_steps + 1) if self.matched_steps else steps

    def cost_name(self, mcmc_steps: int) -> str:
        """The composer's part of a policy cost class (``run.rates.policy_class``)."""
        if self.corrector:
            return f"{self.loop} mcmc{mcmc_steps}"
        if self.matched_steps:
            return f"{self.loop} x{mcmc_steps + 1}"
        return self.loop


COMPOSER_RULES: dict[str, ComposerRule] = {
    "ensemble": ComposerRule("ensemble", (), STEPS, "ensemble"),
    "flow": ComposerRule("flow", (), STEPS, "flow"),
    "mcmc": ComposerRule("flow + MCMC", ("mcmc_steps", "eta"), CORRECTOR_STEPS, "flow", corrector=True),
    # the corrector's count of flow steps, so the same default as mcmc; an ablation of flow
    "mcmc_matched_steps": ComposerRule("flow, MCMC-matched steps", ("mcmc_steps",), CORRECTOR_STEPS, "flow",
                                       matched_steps=True, ablation_base="flow"),
}
COMPOSERS = tuple(COMPOSER_RULES)


def default_steps(composer: str | None) -> int:
    """Euler steps where a method does not say: its composer's (``COMPOSER_RULES``), else STEPS."""
    return COMPOSER_RULES[composer].steps if composer in COMPOSER_RULES else STEPS


@dataclasses.dataclass(frozen=True)
class ComposeConfig:
    """How to compose.

    Attributes:
        composer: one of :data:`COMPOSERS`.
        weighting: one of ``weights.WEIGHTINGS`` (``compose()`` also takes a Weighting or
            fixed weights in its own argument, which then wins).
        normalise_weights: False gives the plain score sum (the true product) under MCMC.
        steps: Euler steps of the flow (N); None: :func:`default_steps` of the composer.
        particles: K samples per call, batched in every stream evaluation; None:
            :data:`DEFAULT_PARTICLES` under a particle weighting, else 1.
        sample_matching: one world z0 mapped into every frame (True), or independent
            prior noise per stream (False).
        mcmc_steps: M corrector steps per flow time (mcmc, mcmc_matched_steps).
        eta: corrector step-size factor, ``h = eta * sigma_t^2``.
        data_scale: c per group (pos m, rot rad, gripper) for sigma_t; None: the prior std.
        final_heads: evaluate every stream once more at t=1 for progress (and the
            weights of a final mean); costs F evaluations.
        keep_states: return the intermediate world states.
    """

    composer: str = "flow"
    weighting: str = "exponential"
    normalise_weights: bool = True
    steps: int | None = None
    particles: int | None = None
    sample_matching: bool = True
    mcmc_steps: int = MCMC_STEPS
    eta: float = ETA
    data_scale: tuple[float, float, float] | None = None
    final_heads: bool = True
    keep_states: bool = False

    def __post_init__(self) -> None:
        if self.composer not in COMPOSERS:
            raise ValueError(f"unknown composer {self.composer!r}; allowed: {', '.join(COMPOSERS)}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"unknown weighting {self.weighting!r}; allowed: {', '.join(WEIGHTINGS)}")
        particle = self.weighting.startswith("particle")
        if self.particles is None:
            object.__setattr__(self, "particles", DEFAULT_PARTICLES if particle else 1)
        if self.steps is None:
            object.__setattr__(self, "steps", default_steps(self.composer))
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"steps must be a positive int, got {self.steps!r}")
        if not isinstance(self.particles, int) or self.particles < 1:
            raise ValueError(f"particles must be a positive int, got {self.particles!r}")
        if particle and self.particles < 2:
            raise ValueError(f"weighting {self.weighting} needs particles >= 2, got {self.particles}")
        if not isinstance(self.mcmc_steps, int) or self.mcmc_steps < 0:
            raise ValueError(f"mcmc_steps must be an int >= 0, got {self.mcmc_steps!r}")
        if not self.eta > 0:
            raise ValueError(f"eta must be > 0, got {self.eta}")


@dataclasses.dataclass
class ComposeResult:
    """The composed sample and diagnostics, world frame.

    state: (B, K, T, 8) composed world states (particle 0 is the lead).
    progress: (B, K, T) composed progress (mean over streams) at the output, or None.
    weights: (B, K' in {1, K}, T, F, 7) the velocity weights of the last Euler step (flow,
        mcmc) or of the final mean (ensemble, and flow/mcmc without sample matching).
    stream_samples: (B, K, T, F, 8) each stream's own world sample (ensemble: its final
        sample; flow/mcmc: its one-step endpoint estimate at the last step, or its own
        final state without sample matching).
    states: intermediate (B, K, T, F', 8) states if ``keep_states``.
    nfe: network evaluations per stream.
    """

    state: torch.Tensor
    progress: torch.Tensor | None
    weights: torch.Tensor
    stream_samples: torch.Tensor
    states: list[torch.Tensor] | None
    nfe: int

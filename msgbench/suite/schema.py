"""The suite schema: what a YAML suite may say, with defaults, validated by pydantic.

A suite is tasks x demo counts x seeds x methods. A method is a single-frame baseline or
an MSG composition (composer x weighting plus the options of the paper's ablations).
``grid:`` entries expand to every combination of their lists (see ``loader``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from msgbench.compose.config import (
    COMPOSER_RULES,
    COMPOSERS,
    CORRECTOR_OPTIONS,
    CORRECTOR_STEPS,
    DEFAULT_PARTICLES,
    ComposeConfig,
    default_steps,
)
from msgbench.compose.weights import WEIGHTINGS
from msgbench.data.demos import HELD_OUT_DEMOS, HELD_OUT_SEED
from msgbench.frames import FRAME_RULES
from msgbench.policy.baselines import BASELINES
from msgbench.policy.flow import STEPS
from msgbench.policy.priors import PRIORS, PriorConfig
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import EARLY_STOP_MIN_DELTA, EARLY_STOP_PATIENCE, TrainConfig
from msgbench.suite import strict
from msgbench.tasks.levels import DEFAULT as DEFAULT_LEVEL
from msgbench.tasks.levels import LEVEL_SEP, UnknownLevelError, level_options
from msgbench.tasks.motion import DEMO_STYLES
from msgbench.tasks.registry import UnknownTaskError, get_task
from msgbench.tasks.rollout import EVAL_SEED_START, VAL_SEED_START, RolloutConfig
from msgbench.tasks.variation import Variation

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# where the defaults of the methods, the model and training come from
COMPOSE, STREAM, TRAIN, ROLLOUT = ComposeConfig(), StreamConfig(), TrainConfig(), RolloutConfig()
# old option name -> its name now, per section; a suite that gives an old name is refused
# with the new one, and cell keys spell the option as it was first keyed (suite.plan)
RENAMED = {"ode_steps": "steps", "conditioning": "condition", "frames": "frame_source"}  # methods
EVAL_RENAMED = {"frames": "frame_rule"}  # eval
DEMO_TRIES = 3  # demo recording tries up to 3 n seeds for n successes (tasks.recording.record_demos)

Composer = Literal[COMPOSERS]  # type: ignore[valid-type]
WeightingName = Literal[WEIGHTINGS]  # type: ignore[valid-type]
Baseline = Literal[BASELINES]  # type: ignore[valid-type]
Prior = Literal[PRIORS]  # type: ignore[valid-type]


class FieldError(ValueError):
    """A check that belongs to a field below the one validated: ``loc`` is the path from
    there (the loader adds it to the error's location, so the message names the field
    and its line)."""

    def __init__(self, loc: tuple[Any, ...], msg: str):
        super().__init__(msg)
        self.loc = loc


# gym.make kwargs that msgbench itself relies on: the value it needs, and why.
RESERVED_ENV_KWARGS: dict[str, tuple[Any, str]] = {
    "control_mode": ("pd_ee_pose", "msgbench's experts and policies send pd_ee_pose actions (EE pose targets)"),
    "obs_mode": ("state", "msgbench reads poses from the simulator and renders cameras itself"),
    "robot_uids": ("panda", "the tasks' experts, TCP frames and gripper commands are the Panda's"),
    "max_episode_steps": (None, "the step budget is the task's; cap evaluation with eval.max_steps"),
    "num_envs": (None, "msgbench sets the number of parallel envs itself"),
}
CUDA_BACKENDS = ("physx_cuda", "gpu", "cuda")


def _is_cuda_backend(v: Any) -> bool:
    return isinstance(v, str) and v.split(":")[0] in CUDA_BACKENDS


def _check_machine(info: ValidationInfo) -> bool:
    """Machine checks (CUDA present) apply to a suite about to run here, not to the
    snapshot of a run read back on another machine."""
    return (info.context or {}).get("check_machine", True)


class Strict(BaseModel):
    """No unknown fields, and no silent conversions: a bool is not an int, nor text a number
    (``suite.strict``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @field_validator("*", mode="before")
    @classmethod
    def _strict_scalars(cls, v: Any, info: ValidationInfo) -> Any:
        try:
            strict.check(cls.model_fields[info.field_name].annotation, v)
        except strict.ScalarError as e:
            raise FieldError(e.loc, str(e)) from None
        return v


def refuse_renamed(v: Any, renamed: dict[str, str]) -> Any:
    """A mapping that gives an option by an old name: refused, naming the new one."""
    if isinstance(v, dict):
        for old, new in renamed.items():
            if old in v:
                raise FieldError((old,), f"{old} is now called {new}: write {new}: {v[old]}")
    return v


class Method(Strict):
    """One evaluated method. Stream options (prior, condition) change the trained streams;
    the others change only the composition. Each option has the name and the default of
    the field it sets: ``ComposeConfig`` (``compose_config``) or ``StreamConfig``."""

    name: str | None = Field(None, description="label in tables; default: built from the options")
    baseline: Baseline | None = None
    composer: Composer | None = None
    weighting: WeightingName | None = None
    prior: Prior = PriorConfig().kind
    condition: bool = STREAM.condition
    sample_matching: bool = COMPOSE.sample_matching
    mcmc_steps: int = Field(COMPOSE.mcmc_steps, ge=0)
    particles: int | None = Field(None, ge=1, description=f"K; default {DEFAULT_PARTICLES} for particle "
                                  "weightings, else 1")
    steps: int | None = Field(None, ge=1, description=f"Euler steps of the flow; default {STEPS}, "
                              f"{CORRECTOR_STEPS} under mcmc and mcmc_matched_steps")
    eta: float = Field(COMPOSE.eta, gt=0)
    normalise_weights: bool = COMPOSE.normalise_weights
    frame_source: Literal["sim", "sift", "dino"] = Field(
        "sim", description="object frames at evaluation: the simulator's, or keypoints with this backbone")

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, v: Any) -> Any:
        return refuse_renamed(v, RENAMED)

    @model_validator(mode="after")
    def _one_kind(self) -> Method:
        if self.baseline is None and self.composer is None:
            raise ValueError("a method needs either baseline (one of " + ", ".join(BASELINES)
                             + ") or composer (one of " + ", ".join(COMPOSERS) + ")")
        if self.baseline is not None and (self.composer or self.weighting):
            raise ValueError("a method is either a baseline or an MSG composition: "
                             "give baseline, or composer + weighting, not both")
        if self.composer is not None and self.weighting is None:
            raise ValueError(f"composer {self.composer!r} needs a weighting (one of {', '.join(WEIGHTINGS)})")
        if self.weighting and self.weighting.startswith("particle") and self.particles is not None \
                and self.particles < 2:
            raise ValueError(f"weighting {self.weighting} needs particles >= 2, got {self.particles}")
        return self

    @property
    def is_msg(self) -> bool:
        return self.composer is not None

    @property
    def unused_options(self) -> set[str]:
        """Options this method never reads: a baseline composes nothing, and a composer reads
        only the corrector options its rule names (``COMPOSER_RULES``)."""
        if not self.is_msg:
            return {"sample_matching", "normalise_weights", *CORRECTOR_OPTIONS}
        return set(CORRECTOR_OPTIONS) - set(COMPOSER_RULES[self.composer].reads)

    @property
    def resolved_steps(self) -> int:
        """The Euler steps this method integrates: given, or its composer's default."""
        return default_steps(self.composer) if self.steps is None else self.steps

    def compose_config(self) -> ComposeConfig:
        """The ComposeConfig of an MSG method (defaults resolved there: particles, ...)."""
        if not self.is_msg:
            raise ValueError(f"baseline {self.baseline} composes nothing")
        return ComposeConfig(composer=self.composer, weighting=self.weighting,
                             normalise_weights=self.normalise_weights, steps=self.steps,
                             particles=self.particles, sample_matching=self.sample_matching,
                             mcmc_steps=self.mcmc_steps, eta=self.eta)
    def label(self) -> str:
        """The method's name in tables: given, or the kind plus every non-default option."""
        if self.name:
            return self.name
        base = self.baseline if self.baseline else f"msg:{self.composer}:{self.weighting}"
        defaults = Method(baseline="global") if self.baseline else Method(composer="flow", weighting="constant")
        skip = {"name", "baseline", "composer", "weighting", "particles", "steps"}
        if self.baseline:
            skip |= self.unused_options
        extras = [f"{f}={getattr(self, f)}" for f in type(self).model_fields
                  if f not in skip and getattr(self, f) != getattr(defaults, f)]
        if self.resolved_steps != default_steps(self.composer):  # as particles: shown where not the default
            extras.append(f"steps={self.resolved_steps}")
        if self.is_msg:
            k = self.compose_config().particles
            if k != defaults.compose_config().particles and not (self.weighting.startswith("particle")
                                                                 and k == DEFAULT_PARTICLES):
                extras.append(f"K={k}")
        return base + "".join(f"+{e}" for e in extras)


class TaskEntry(Strict):
    """A task, optionally with extra ``gym.make`` kwargs and a variation level (both change
    the demos too). ``PickCube@wide`` is short for ``{name: PickCube, level: wide}``."""

    name: str
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    level: str = Field(DEFAULT_LEVEL, description="a named variation level of the task (msgbench.tasks.levels), "
                       "for its demos and its evaluation; default: the task as it is")

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, v: Any) -> Any:
        if isinstance(v, str):
            name, _, level = v.partition(LEVEL_SEP)
            return {"name": name, "level": level} if level else {"name": name}
        return v

    @property
    def label(self) -> str:
        """The task's name in tables: its name, with ``@level`` unless the level is the default."""
        return self.name if self.level == DEFAULT_LEVEL else f"{self.name}{LEVEL_SEP}{self.level}"

    def variation(self) -> dict[str, Any]:
        """The level's variation options ({} for the default level)."""
        return level_options(self.name, self.level)

    @model_validator(mode="after")
    def _known_level(self) -> TaskEntry:
        try:
            self.variation()
        except UnknownLevelError as e:
            raise FieldError(("level",), str(e)) from None
        return self

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        try:
            return get_task(v).name
        except UnknownTaskError as e:
            raise ValueError(str(e)) from None

    @field_validator("env_kwargs")
    @classmethod
    def _not_reserved(cls, v: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        for key, value in v.items():
            if key in RESERVED_ENV_KWARGS:
                need, why = RESERVED_ENV_KWARGS[key]
                if need is None:
                    raise FieldError((key,), f"msgbench sets {key} itself: {why} (got {value!r})")
                if value != need:
                    raise FieldError((key,), f"must be {need!r} (or left out): {why} (got {value!r})")
            if key == "sim_backend" and _is_cuda_backend(value) and _check_machine(info):
                if not torch.cuda.is_available():
                    raise FieldError((key,), f"{value!r} runs the simulation on a CUDA GPU, and torch sees no "
                                             "CUDA device here; use physx_cpu (the default) or run on a GPU machine")
        return v


class EarlyStopOptions(Strict):
    """Stop a stream once its held-out chunk error has not improved for ``patience`` steps
    by ``min_delta`` of the best (checked every ``check_every``), on ``held_out`` demos recorded from ``HELD_OUT_SEED``
    that no stream trains on; the best checked weights are kept. The defaults are the
    measured ones (benchmarks/early_stop.py, docs/tuning.md "Early stopping")."""

    patience: int = Field(EARLY_STOP_PATIENCE, ge=1)
    check_every: int = Field(TRAIN.check_every, ge=1)
    min_delta: float = Field(EARLY_STOP_MIN_DELTA, ge=0, lt=1, description="the fraction of the best error "
                             "an improvement must take off")
    held_out: int = Field(HELD_OUT_DEMOS, ge=1, le=50, description="held-out demos per task")


class TrainOptions(Strict):
    """steps per stream (with early_stop, the most), or a fixed number of epochs over each
    stream's samples (the same for every demo count, as in the paper's data-scaling study).
    early_stop: true (the measured defaults), false, or its options."""

    steps: int = Field(TRAIN.steps, ge=1)
    epochs: float | None = Field(None, gt=0)
    batch: int = Field(TRAIN.batch, ge=1)
    lr: float = Field(TRAIN.lr, gt=0)
    early_stop: EarlyStopOptions | None = None

    @field_validator("early_stop", mode="before")
    @classmethod
    def _switch(cls, v: Any) -> Any:
        """``true`` is the measured defaults, ``false`` the full budget."""
        if v is True:
            return {}
        return None if v is False else v


class ModelOptions(Strict):
    horizon: int = Field(STREAM.horizon, ge=2)
    down_dims: tuple[int, ...] = Field(STREAM.net.down_dims, min_length=1)


class EvalOptions(Strict):
    """split: test (seeds from 10_000) or val (seeds from 5_000, for tuning). The rollout's
    options take their defaults from ``RolloutConfig`` (``rollout_config`` builds it)."""

    episodes: int = Field(30, ge=1)
    split: Literal["test", "val"] = "test"
    exec_horizon: int = Field(ROLLOUT.exec_horizon, ge=1)
    max_steps: int | None = Field(ROLLOUT.max_steps, ge=1, description="cap on env steps; default: the task's budget")
    frame_rule: Literal[FRAME_RULES] = Field(  # type: ignore[valid-type]
        ROLLOUT.frame_rule, description="when held object frames are read: at each skill's start, or at every chunk")
    skill_timeouts: bool = Field(True, description="end a skill that overruns twice its longest demo")
    stop_on_success: bool = Field(ROLLOUT.stop_on_success, description="end an episode at its first success: "
                                  "fewer steps, but success at the end (the episode's last step) is then not "
                                  "measured")
    batch: int | None = Field(None, ge=1, description="episodes run together in one worker; default: all the "
                              "cell's episodes, capped (run.stages.MAX_BATCH). Results do not depend on it")

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, v: Any) -> Any:
        return refuse_renamed(v, EVAL_RENAMED)

    def rollout_config(self, skill_timeouts: Sequence[int] | None = None, **record: bool) -> RolloutConfig:
        """The rollout loop's options: these, the per-skill budgets (when ``skill_timeouts``
        is on) and the ``record_*`` flags of the traces."""
        return RolloutConfig(exec_horizon=self.exec_horizon, frame_rule=self.frame_rule,
                             skill_timeouts=skill_timeouts if self.skill_timeouts else None,
                             max_steps=self.max_steps, stop_on_success=self.stop_on_success, **record)


class TraceOptions(Strict):
    """Rerun recordings of the first ``episodes`` episodes of each cell (0: none); with
    ``camera``, a camera image at every step of those episodes too."""

    episodes: int = Field(0, ge=0)
    camera: bool = False


class PerceptionOptions(Strict):
    """For methods with keypoint frames: the scene the references are taken in (the demos'
    appearance), the acceptance threshold, and the objects' symmetry for frame errors."""

    reference: dict[str, Any] = Field(default_factory=lambda: {"textured": True})
    min_confidence: float = Field(0.5, ge=0, le=1)
    symmetry: str = "C1"
    dino_weights: str | None = Field(None, description="DINOv2 weights: a model folder or checkpoint file "
                                     "(default: $MSGBENCH_DINO_WEIGHTS, then the cache's weights/dinov2-small)")


class RunOptions(Strict):
    max_retries: int = Field(1, ge=0)


class Suite(Strict):
    name: str
    description: str = ""
    tasks: list[TaskEntry] = Field(min_length=1)
    demos: list[int] = Field(min_length=1)
    seeds: list[int] = Field([0], min_length=1)
    demo_seed: int = Field(0, ge=0, description="first reset seed of the demos")
    demo_style: Literal[DEMO_STYLES] = Field(  # type: ignore[valid-type]
        "planner", description="planner: straight to target-relative poses after a grasp; waypoints: a lift "
        "attached to the grasped object first, as RLBench's waypoints (docs/tasks.md)")
    methods: list[Method] = Field(min_length=1)
    train: TrainOptions = TrainOptions()
    model: ModelOptions = ModelOptions()
    eval: EvalOptions = EvalOptions()
    traces: TraceOptions = TraceOptions()
    run: RunOptions = RunOptions()
    variations: dict[str, dict[str, Any]] = Field(
        default_factory=lambda: {"default": {}},
        description="evaluation scenes by name: variation options over the task's (demos stay default)")
    perception: PerceptionOptions = PerceptionOptions()

    @field_validator("variations")
    @classmethod
    def _variations(cls, v: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        if not v:
            raise ValueError("needs at least one variation (default: {default: {}})")
        for name, options in v.items():
            if not NAME_PATTERN.match(name):
                raise ValueError(f"variation name {name!r} must be a plain name (letters, digits, '-', '_', '.')")
            try:
                Variation.from_options(dict(options))
            except (TypeError, ValueError) as e:
                raise ValueError(f"variation {name!r}: {e}") from None
        return v

    @field_validator("name")
    @classmethod
    def _plain_name(cls, v: str) -> str:
        if not NAME_PATTERN.match(v) or ".." in v:
            raise ValueError(f"must be a plain folder name (letters, digits, '-', '_', '.'), since the "
                             f"results go to results/<name>; got {v!r}")
        return v

    @field_validator("demos")
    @classmethod
    def _positive_demos(cls, v: list[int]) -> list[int]:
        bad = [n for n in v if n < 1]
        if bad:
            raise ValueError(f"demo counts must be >= 1, got {bad}")
        return sorted(set(v))

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: list[int]) -> list[int]:
        bad = [s for s in v if s < 0]
        if bad:
            raise ValueError(f"seeds must be >= 0, got {bad}")
        return sorted(set(v))

    @model_validator(mode="after")
    def _unique_methods(self) -> Suite:
        seen_label: dict[str, int] = {}
        seen_opts: dict[str, int] = {}
        for i, m in enumerate(self.methods):
            opts = m.model_copy(update={"name": None}).label()  # the options alone
            for seen, key, what in ((seen_opts, opts, "options"), (seen_label, m.label(), "name")):
                if key in seen:
                    raise ValueError(f"methods[{seen[key]}] and methods[{i}] have the same {what} ({key}); "
                                     "remove one, or change it")
                seen[key] = i
        names = [t.label for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"tasks are listed twice: {names} (a task may be listed once per level)")
        return self

    @model_validator(mode="after")
    def _horizons(self) -> Suite:
        if self.eval.exec_horizon > self.model.horizon:
            raise FieldError(("eval", "exec_horizon"),
                             f"executes {self.eval.exec_horizon} actions of each chunk, but the model predicts "
                             f"{self.model.horizon} (model.horizon); use at most {self.model.horizon}")
        return self

    @model_validator(mode="after")
    def _demo_seeds_apart(self) -> Suite:
        """Demos are recorded from reset seeds demo_seed, demo_seed + 1, ... (failed seeds
        skipped, up to ``DEMO_TRIES`` x n of them): none may be an evaluation seed."""
        start = EVAL_SEED_START if self.eval.split == "test" else VAL_SEED_START
        lo, hi = self.demo_seed, self.demo_seed + DEMO_TRIES * max(self.demos)  # demo seeds: [lo, hi)
        elo, ehi = start, start + self.eval.episodes
        if lo < ehi and elo < hi:
            raise FieldError(("demo_seed",),
                             f"{max(self.demos)} demos from seed {lo} may use reset seeds {lo}..{hi - 1} (failed "
                             f"seeds are skipped, up to {DEMO_TRIES} x {max(self.demos)} tried), which overlaps the "
                             f"{self.eval.split} seeds {elo}..{ehi - 1} it is evaluated on; use demo_seed <= "
                             f"{max(0, elo - DEMO_TRIES * max(self.demos))} or >= {ehi}")
        stop = self.train.early_stop
        if stop is not None:  # the held-out demos: seen by no stream and no evaluation
            hlo, hhi = HELD_OUT_SEED, HELD_OUT_SEED + DEMO_TRIES * stop.held_out
            for what, a, b in (("the demos' seeds", lo, hi), (f"the {self.eval.split} seeds", elo, ehi)):
                if a < hhi and hlo < b:
                    raise FieldError(("train", "early_stop", "held_out"),
                                     f"{stop.held_out} held-out demos from seed {HELD_OUT_SEED} may use reset seeds "
                                     f"{hlo}..{hhi - 1}, which overlaps {what} {a}..{b - 1}; hold out fewer demos "
                                     "or move demo_seed")
        return self

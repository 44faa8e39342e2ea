"""A suite's plan: its cells, and the demo and stream jobs they need, each with a content key.

Pure: nothing here runs a simulator or trains. A stream is one job however many methods
use it (the 24 method variants of the paper's Tab. II on one (task, demos, seed) need
each stream once), and its key is the stream cache's own key.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cached_property
from pathlib import Path
from typing import Any

from msgbench import versions
from msgbench.cache import content_key
from msgbench.data.demos import HELD_OUT_SEED, demo_set_dir
from msgbench.policy.baselines import StreamChoice, baseline_streams, msg_streams
from msgbench.policy.network import NetConfig
from msgbench.policy.priors import PriorConfig
from msgbench.policy.store import stream_path
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig
from msgbench.suite.schema import DEFAULT_LEVEL, EVAL_RENAMED, RENAMED, EvalOptions, Method, Suite, TaskEntry
from msgbench.tasks.registry import get_task
from msgbench.tasks.rollout import EVAL_SEED_START, VAL_SEED_START
from msgbench.tasks.spec import TaskSpec

# options renamed since cells were first keyed: the key spells them as it did then
KEY_NAMES = {new: old for old, new in RENAMED.items()}
EVAL_KEY_NAMES = {new: old for old, new in EVAL_RENAMED.items()}
# eval options that are not the rollout's: the seeds (the key holds them apart) and the
# batch (results do not depend on it)
EVAL_NOT_KEYED = {"episodes", "split", "batch"}


def task_spec(entry: TaskEntry) -> TaskSpec:
    """The task as the entry has it: its env kwargs and its level's variation options over
    the spec's (so they reach the demos, through the demo key, and every evaluation scene)."""
    spec = get_task(entry.name)
    if entry.env_kwargs:
        spec = dataclasses.replace(spec, env_kwargs={**spec.env_kwargs, **entry.env_kwargs})
    level = entry.variation()
    if level:
        spec = dataclasses.replace(spec, variation={**spec.variation, **level})
    return spec


def task_identity(entry: TaskEntry) -> dict[str, Any]:
    """The task as a cell's key holds it: the level only where it is not the default, so
    the keys of cells made before levels existed hold."""
    return entry.model_dump(exclude={"level"} if entry.level == DEFAULT_LEVEL else set())


@dataclasses.dataclass(frozen=True)
class DemoJob:
    task: TaskEntry
    n: int
    seed: int
    style: str = "planner"  # the demo style (tasks.motion.DEMO_STYLES)

    @property
    def spec(self) -> TaskSpec:
        """The task as its demos are recorded: the entry's level and env kwargs, this style
        (the planner's where the task's expert moves the same in both)."""
        return task_spec(self.task).in_style(self.style)

    @cached_property
    def key(self) -> str:
        return self.spec.demo_key(self.n, self.seed)

    def path(self, root: Path | None = None) -> Path:
        return demo_set_dir(self.task.name, self.key, root)


@dataclasses.dataclass(frozen=True)
class StreamJob:
    """One stream to train. With ``epochs``, the step count follows from the number of
    training samples, known once the demos exist (``train_config(n_samples)``)."""

    demos: DemoJob
    choice: StreamChoice
    cfg: StreamConfig
    train: TrainConfig
    epochs: float | None = None
    held_out: DemoJob | None = None  # the demos that early stopping checks on (train.patience)

    @cached_property
    def id(self) -> str:
        """Identity before the step count is resolved (equal to the key's inputs otherwise)."""
        held = dict(held_out=self.held_out.key) if self.held_out else {}  # absent: the keys of before
        return content_key(dict(demos=self.demos.key, choice=dataclasses.asdict(self.choice),
                                cfg=self.cfg.to_dict(), train=self.train.to_dict(), epochs=self.epochs,
                                code=versions.TRAIN_VERSION, **held))

    @property
    def demo_keys(self) -> tuple[str, ...]:
        """The demo sets it needs: its own, and the held-out one when it stops early."""
        return (self.demos.key,) + ((self.held_out.key,) if self.held_out else ())

    def train_config(self, n_samples: int | None = None) -> TrainConfig:
        if self.epochs is None:
            return self.train
        if n_samples is None:
            raise ValueError("an epoch budget needs the number of training samples")
        steps = max(1, math.ceil(self.epochs * n_samples / self.train.batch))
        return dataclasses.replace(self.train, steps=steps)

    def path(self, n_samples: int | None = None, root: Path | None = None) -> Path:
        return stream_path((self.demos.task.name, self.demos.key), self.choice, self.cfg,
                           self.train_config(n_samples), root,
                           held_out=self.held_out.key if self.held_out else None)

    def to_dict(self) -> dict[str, Any]:
        held = dict(held_out=self.held_out.key) if self.held_out else {}
        return dict(skill=self.choice.skill, frame=self.choice.frame, context=list(self.choice.context),
                    cfg=self.cfg.to_dict(), train=self.train.to_dict(), epochs=self.epochs, **held)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One evaluated (task, demo count, seed, method)."""

    suite: str
    task: TaskEntry
    n_demos: int
    seed: int
    method: Method
    demos: DemoJob
    streams: tuple[tuple[StreamJob, ...], ...]  # per skill, in the skill's frame order
    eval_seeds: tuple[int, ...]
    eval: EvalOptions
    trace_episodes: int
    variation: str = "default"
    variation_options: dict[str, Any] = dataclasses.field(default_factory=dict)
    perception: dict[str, Any] = dataclasses.field(default_factory=dict)
    trace_camera: bool = False  # traced episodes record camera images (not part of the key)

    @cached_property
    def key(self) -> str:
        return content_key(self.identity())

    def identity(self) -> dict[str, Any]:
        """Exactly what changes the cell's results (not its label, not its traces), with the
        evaluation code's version (``versions.EVAL_VERSION``). Options at their defaults that
        came later (frame_source, variation) stay out, and so do options the method never reads
        (a change of their defaults keeps its key); renamed options keep the name they were
        first keyed under (``KEY_NAMES``), so earlier keys hold."""
        dump = self.method.model_dump(exclude={"name", *self.method.unused_options})
        method = {KEY_NAMES.get(k, k): v for k, v in dump.items()}
        method[KEY_NAMES["steps"]] = self.method.resolved_steps  # the default and the same number given: one cell
        if method[KEY_NAMES["frame_source"]] == "sim":
            del method[KEY_NAMES["frame_source"]]
        rollout = {EVAL_KEY_NAMES.get(k, k): v for k, v in self.eval.model_dump(exclude=EVAL_NOT_KEYED).items()}
        out = dict(code=versions.EVAL_VERSION, task=task_identity(self.task), demos=self.demos.key, seed=self.seed,
                   method=method,
                   streams=[[s.id for s in skill] for skill in self.streams],
                   eval=rollout,
                   eval_seeds=[self.eval_seeds[0], len(self.eval_seeds)])
        if self.variation_options:
            out["variation"] = self.variation_options
        if self.method.frame_source != "sim":
            out["perception"] = self.perception
        return out

    def describe(self) -> dict[str, Any]:
        m = self.method
        return dict(suite=self.suite, key=self.key, task=self.task.name, level=self.task.level,
                    demos=self.n_demos, seed=self.seed,
                    method=m.label(), kind="msg" if m.is_msg else "baseline",
                    baseline=m.baseline, composer=m.composer, weighting=m.weighting,
                    particles=m.compose_config().particles if m.is_msg else 1,
                    options={**m.model_dump(exclude={"name", "baseline", "composer", "weighting", "particles"}),
                             "steps": m.resolved_steps},
                    eval=self.eval.model_dump(exclude={"episodes", "split"}),
                    eval_seeds=[self.eval_seeds[0], self.eval_seeds[-1]],
                    demo_key=self.demos.key, variation=self.variation, variation_options=self.variation_options,
                    frame_source=m.frame_source)


@dataclasses.dataclass
class Plan:
    suite: Suite
    cells: list[Cell]
    demo_jobs: dict[str, DemoJob]
    stream_jobs: dict[str, StreamJob]

    @property
    def episodes(self) -> int:
        return sum(len(c.eval_seeds) for c in self.cells)


def stream_config(suite: Suite, method: Method) -> StreamConfig:
    return StreamConfig(horizon=suite.model.horizon, net=NetConfig(down_dims=tuple(suite.model.down_dims)),
                        prior=PriorConfig(kind=method.prior), condition=method.condition,
                        frame_rule=suite.eval.frame_rule)


def method_choices(spec: TaskSpec, method: Method) -> list[list[StreamChoice]]:
    if method.is_msg:
        return msg_streams(spec)
    return [[c] for c in baseline_streams(spec, method.baseline)]


def make_plan(suite: Suite) -> Plan:
    start = EVAL_SEED_START if suite.eval.split == "test" else VAL_SEED_START
    eval_seeds = tuple(range(start, start + suite.eval.episodes))
    cells, demo_jobs, stream_jobs = [], {}, {}
    for entry in suite.tasks:
        spec = task_spec(entry)
        stop, held_out = suite.train.early_stop, None
        if stop is not None:  # one held-out set per task entry, whatever the demo count
            held_out = DemoJob(entry, stop.held_out, HELD_OUT_SEED, suite.demo_style)
            demo_jobs.setdefault(held_out.key, held_out)
        for n in suite.demos:
            dj = DemoJob(entry, n, suite.demo_seed, suite.demo_style)
            demo_jobs.setdefault(dj.key, dj)
            for seed in suite.seeds:
                stopping = {} if stop is None else dict(patience=stop.patience, check_every=stop.check_every,
                                                        min_delta=stop.min_delta)
                train = TrainConfig(steps=suite.train.steps, batch=suite.train.batch, lr=suite.train.lr, seed=seed,
                                    **stopping)
                for method in suite.methods:
                    cfg = stream_config(suite, method)
                    skills = []
                    for choices in method_choices(spec, method):
                        jobs = []
                        for c in choices:
                            job = StreamJob(dj, c, cfg, train, suite.train.epochs, held_out)
                            jobs.append(stream_jobs.setdefault(job.id, job))
                        skills.append(tuple(jobs))
                    # exclude_none: an unset option (dino_weights) keeps the keys it came after
                    for vname, voptions in suite.variations.items():
                        cells.append(Cell(suite.name, entry, n, seed, method, dj, tuple(skills), eval_seeds,
                                          suite.eval, suite.traces.episodes, vname, dict(voptions),
                                          suite.perception.model_dump(exclude_none=True),
                                          suite.traces.camera))
    return Plan(suite, cells, demo_jobs, stream_jobs)

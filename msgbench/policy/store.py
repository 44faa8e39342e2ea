"""Trained streams cached by content key: every option that changes a stream, and nothing else.

A stream is shared by every policy (baseline or MSG composer) that uses it: the key
holds the demo set, the skill, the frame, the stream config, the training config and the
training code's version (``versions.TRAIN_VERSION``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from msgbench import versions
from msgbench.cache import cache_root, content_key
from msgbench.data.dataset import stream_samples
from msgbench.data.demos import DemoSet
from msgbench.policy.baselines import StreamChoice
from msgbench.policy.checkpoint import FORMAT_VERSION, load_stream, save_stream
from msgbench.policy.stream import StreamConfig, StreamModel
from msgbench.policy.train import TrainConfig, train_stream


def stream_key(demos: DemoSet | tuple[str, str], choice: StreamChoice, cfg: StreamConfig,
               train: TrainConfig, held_out: str | None = None) -> str:
    """The content key; ``demos`` is a DemoSet or its (task, key), so that a planner can
    compute keys before the demos exist; ``held_out``: the key of the demo set that early
    stopping checks on (absent from the key without one, as before early stopping)."""
    task, demo_key = (demos.task, demos.key) if isinstance(demos, DemoSet) else demos
    payload = dict(format=FORMAT_VERSION, code=versions.TRAIN_VERSION, demos=demo_key, task=task, skill=choice.skill,
                   frame=choice.frame, context=list(choice.context), config=cfg.to_dict(),
                   train=train.to_dict())
    if held_out is not None:
        payload["held_out"] = held_out
    return content_key(payload)


def stream_path(demos: DemoSet | tuple[str, str], choice: StreamChoice, cfg: StreamConfig,
                train: TrainConfig, root: Path | None = None, held_out: str | None = None) -> Path:
    cfg = dataclasses.replace(cfg, context=tuple(choice.context))  # the choice decides the context
    safe_frame = choice.frame.replace(":", "-")
    key = stream_key(demos, choice, cfg, train, held_out)
    task = demos.task if isinstance(demos, DemoSet) else demos[0]
    return (root or cache_root()) / "streams" / task / f"s{choice.skill}-{safe_frame}-{key}.safetensors"


def get_stream(demos: DemoSet, choice: StreamChoice, cfg: StreamConfig, train: TrainConfig, *,
               root: Path | None = None, progress: Callable[[int, float], None] | None = None,
               held_out: DemoSet | None = None, resume_dir: Path | None = None) -> tuple[StreamModel, bool]:
    """The cached stream for these options, trained now if absent. Returns (model, was_cached).
    ``held_out``: the demos that early stopping (``train.patience``) checks on.
    ``resume_dir``: where a training saves its state as it goes (``resume_path``), so that
    one cut short goes on from there; the state is removed once the stream is saved.

    Raises:
        CheckpointError: the cached file is damaged (its SHA-256 differs); the message
            names it. It is never trained over silently.
    """
    cfg = dataclasses.replace(cfg, context=tuple(choice.context))
    path = stream_path(demos, choice, cfg, train, root,  # same key as the caller's cfg
                       held_out=held_out.key if held_out is not None else None)
    if path.exists():
        return load_stream(path), True
    samples = stream_samples(demos.demos, choice.skill, choice.frame, cfg.horizon, cfg.frame_rule, choice.context)
    held = None if held_out is None else stream_samples(held_out.demos, choice.skill, choice.frame, cfg.horizon,
                                                         cfg.frame_rule, choice.context)
    resume = None if resume_dir is None else resume_path(resume_dir, path)
    model = train_stream(samples, cfg, train, frame=choice.frame, skill=choice.skill, task=demos.task,
                         progress=progress, held_out=held, resume=resume)
    extra = dict(demos=demos.key, seeds=demos.meta.get("seeds"))
    if held_out is not None:  # not where it resumed: the file is the same either way
        fit = dataclasses.asdict(model.fit_record)
        extra.update(held_out=held_out.key, **{k: v for k, v in fit.items() if k != "resumed_at"})
    save_stream(model, path, extra=extra)
    if resume is not None:
        resume.unlink(missing_ok=True)
    return model, False


def resume_path(resume_dir: Path, stream: Path) -> Path:
    """The file of a stream's training state under ``resume_dir``: named by the stream's
    file (its task, skill, frame and content key), so a state serves those options alone."""
    return Path(resume_dir) / stream.parent.name / f"{stream.stem}.training.pt"

"""A training cut short goes on from its saved state: the weights are those of one
uninterrupted training, bit for bit, with and without early stopping; a damaged state is
set aside and training starts over; get_stream removes the state once the stream is saved
(a whole run leaving none behind: tests/test_driver.py)."""

import pytest
import torch

from msgbench.data.dataset import stream_samples
from msgbench.policy import train as train_module
from msgbench.policy.baselines import StreamChoice
from msgbench.policy.network import NetConfig
from msgbench.policy.store import get_stream, resume_path, stream_path
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig, train_stream

CONFIGS = {"mlp": StreamConfig(net=NetConfig(kind="mlp")),
           "unet": StreamConfig(net=NetConfig(down_dims=(16, 32), time_dim=16))}


class CutShort(Exception):
    """Stands for Ctrl-C or the end of the machine's session, after ``at`` steps."""


@pytest.fixture(scope="module")
def samples(pick_demos):
    demos = pick_demos.demos
    cfg = CONFIGS["mlp"]
    return stream_samples(demos[:2], 0, "cube", cfg.horizon), stream_samples(demos[2:], 0, "cube", cfg.horizon)


def _train(samples, cfg, train, **kw):
    return train_stream(samples, cfg, train, frame="cube", skill=0, task="PickCube", **kw)


def _cut_at(at):
    def progress(step, loss):
        if step == at:
            raise CutShort
    return progress


def _same(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("net", sorted(CONFIGS))
def test_a_resumed_training_has_the_weights_of_one_uninterrupted(samples, tmp_path, net):
    train_samples, _ = samples
    cfg, train = CONFIGS[net], TrainConfig(steps=40, batch=16)
    whole = _train(train_samples, cfg, train)
    state = tmp_path / "state.pt"
    with pytest.raises(CutShort):  # saved after every step, cut after the 17th
        _train(train_samples, cfg, train, resume=state, resume_every_s=0.0, progress=_cut_at(17))
    assert state.exists()
    resumed = _train(train_samples, cfg, train, resume=state, resume_every_s=0.0)
    assert resumed.fit_record.resumed_at == 17 and resumed.fit_record.steps == 40
    assert _same(whole, resumed)
    fresh = _train(train_samples, cfg, train, resume=tmp_path / "none.pt")  # no state: from the start
    assert fresh.fit_record.resumed_at == 0 and _same(whole, fresh)


def test_a_resumed_early_stop_keeps_its_best_check(samples, tmp_path):
    train_samples, held = samples
    cfg = CONFIGS["mlp"]
    train = TrainConfig(steps=200, batch=16, patience=30, check_every=10, min_delta=0.05)
    whole = _train(train_samples, cfg, train, held_out=held)
    assert whole.fit_record.steps < 200  # it stops early
    state = tmp_path / "state.pt"
    cut = whole.fit_record.best_step + 5  # past the best check, so the state must carry it
    with pytest.raises(CutShort):
        _train(train_samples, cfg, train, held_out=held, resume=state, resume_every_s=0.0, progress=_cut_at(cut))
    resumed = _train(train_samples, cfg, train, held_out=held, resume=state)
    assert (resumed.fit_record.steps, resumed.fit_record.best_step, resumed.fit_record.held_out_error) == \
        (whole.fit_record.steps, whole.fit_record.best_step, whole.fit_record.held_out_error)
    assert _same(whole, resumed)


def test_a_damaged_state_is_set_aside_and_training_starts_over(samples, tmp_path, caplog):
    train_samples, _ = samples
    cfg, train = CONFIGS["mlp"], TrainConfig(steps=20, batch=16)
    state = tmp_path / "state.pt"
    state.write_bytes(b"not a training state")
    model = _train(train_samples, cfg, train, resume=state)
    assert model.fit_record.resumed_at == 0 and _same(model, _train(train_samples, cfg, train))
    assert not state.exists() and (tmp_path / "state.pt.bad").exists()
    assert "cannot be resumed" in caplog.text


def test_the_time_between_saves_decides_whether_a_state_is_written(samples, tmp_path):
    train_samples, _ = samples
    cfg, train = CONFIGS["mlp"], TrainConfig(steps=20, batch=16)
    with pytest.raises(CutShort):
        _train(train_samples, cfg, train, resume=tmp_path / "state.pt", resume_every_s=3600.0, progress=_cut_at(15))
    assert not (tmp_path / "state.pt").exists()  # nothing due within the hour


def test_get_stream_resumes_and_removes_the_state_once_saved(pick_demos, tmp_path, monkeypatch):
    monkeypatch.setattr(train_module, "RESUME_EVERY_S", 0.0)
    choice = StreamChoice(skill=0, frame="cube")
    cfg, train = CONFIGS["mlp"], TrainConfig(steps=30, batch=16)
    cache, states = tmp_path / "cache", tmp_path / "training"
    state = resume_path(states, stream_path(pick_demos, choice, cfg, train, cache))
    assert state.parent.name == "PickCube" and state.name.endswith(".training.pt")
    with pytest.raises(CutShort):
        get_stream(pick_demos, choice, cfg, train, root=cache, resume_dir=states, progress=_cut_at(12))
    assert state.exists() and not stream_path(pick_demos, choice, cfg, train, cache).exists()
    model, cached = get_stream(pick_demos, choice, cfg, train, root=cache, resume_dir=states)
    assert not cached and model.fit_record.resumed_at > 0 and not state.exists()
    whole, _ = get_stream(pick_demos, choice, cfg, train, root=tmp_path / "other")
    assert _same(whole, model)

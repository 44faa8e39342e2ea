"""Policy building blocks against known answers: units, flow path, priors, logvar targets,
ACPL frames, checkpoints and error paths. Tiny models; no simulator."""

import math

import pytest
import torch

import msgbench.geometry as g
from msgbench.data.dataset import StreamSamples
from msgbench.policy.checkpoint import CheckpointError, load_stream, save_stream
from msgbench.policy.flow import euler_step, geodesic, integrate, target_velocity
from msgbench.policy.network import NetConfig
from msgbench.policy.priors import MixtureData, PriorConfig, sample_prior
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import TrainConfig, TrainingError, build_stream, train_stream
from msgbench.policy.units import Normalizer, convert
from msgbench.policy.variance import grouped, variance_table

DT = torch.float64


# ------------------------------------------------------------------ units
def test_unit_conversions_known_values_and_round_trip():
    norm = Normalizer((1.0, 2.0, 3.0), 0.5)
    x = torch.tensor([[2.0, 2.0, 2.0, 0.7, -0.1, 0.2, 0.3]], dtype=DT)
    assert torch.allclose(convert("position", x, norm, to="model")[0, :3], torch.tensor([2.0, 0.0, -2.0], dtype=DT))
    assert torch.allclose(convert("velocity", x, norm, to="world")[0, :3], x[0, :3] * 0.5)
    assert torch.allclose(convert("score", x, norm, to="world")[0, :3], x[0, :3] / 0.5)
    assert torch.allclose(convert("std", x, norm, to="model")[0, :3], x[0, :3] / 0.5)
    lv = convert("logvar", x, norm, to="world")
    assert torch.allclose(lv[0, :3], x[0, :3] + 2 * math.log(0.5))
    for kind in ("position", "velocity", "score", "logvar", "std"):
        y = convert(kind, convert(kind, x, norm, to="world"), norm, to="model")
        assert torch.allclose(y, x), kind
        assert torch.equal(convert(kind, x, norm, to="world")[0, 3:], x[0, 3:])  # rotations never scaled
    grouped_lv = torch.tensor([[0.0, 0.0]], dtype=DT)
    assert torch.allclose(norm.to_world("logvar", grouped_lv, linear=slice(0, 1)),
                          torch.tensor([[2 * math.log(0.5), 0.0]], dtype=DT))
    with pytest.raises(ValueError, match="unknown unit kind"):
        convert("speed", x, norm, to="world")


def test_normalizer_fit_is_isotropic():
    spread = torch.tensor([0.1, 0.01, 0.01], dtype=DT)
    pts = torch.randn(500, 3, dtype=DT, generator=torch.Generator().manual_seed(0)) * spread + 1
    norm = Normalizer.fit(pts)
    assert isinstance(norm.alpha, float)
    assert abs(norm.alpha - float((pts - pts.mean(0)).square().sum(-1).mean().sqrt())) < 1e-12
    assert torch.allclose(torch.tensor(norm.shift, dtype=DT), pts.mean(0))


def test_normalization_commutes_with_frame_rotation():
    # the property per-axis scaling would break: rotating the data rotates its normalised image
    gen = torch.Generator().manual_seed(1)
    pts = torch.randn(200, 3, dtype=DT, generator=gen) * torch.tensor([0.2, 0.05, 0.01], dtype=DT)
    q = g.quat_exp(torch.tensor([0.3, -0.5, 0.9], dtype=DT))
    rot = g.quat_rotate(q, pts)
    a, b = Normalizer.fit(pts), Normalizer.fit(rot)
    assert abs(a.alpha - b.alpha) < 1e-12
    na = a.to_model("position", pts)
    nb = b.to_model("position", rot)
    assert torch.allclose(g.quat_rotate(q, na), nb, atol=1e-10)


# ------------------------------------------------------------------ flow
def _state(n, T, seed):
    gen = torch.Generator().manual_seed(seed)
    q = g.quat_exp(torch.randn(n, T, 3, dtype=DT, generator=gen))
    pos, grip = torch.randn(n, T, 3, dtype=DT, generator=gen), torch.randn(n, T, 1, dtype=DT, generator=gen)
    return torch.cat([pos, q, grip], -1)


def test_geodesic_endpoints_and_constant_velocity_integration():
    z0, z1 = _state(3, 4, 0), _state(3, 4, 1)
    assert torch.allclose(geodesic(z0, z1, torch.zeros(3, dtype=DT)), z0, atol=1e-12)
    end = geodesic(z0, z1, torch.ones(3, dtype=DT))
    assert torch.allclose(end[..., :3], z1[..., :3]) and torch.allclose(end[..., 7:], z1[..., 7:])
    assert float(g.quat_angle(end[..., 3:7], z1[..., 3:7]).max()) < 1e-9
    u = target_velocity(z0, z1)
    # following the constant target velocity with any number of Euler steps lands on z1
    for steps in (1, 7):
        out = integrate(lambda z, t: u, z0, steps=steps)
        assert torch.allclose(out[..., :3], z1[..., :3], atol=1e-10)
        assert float(g.quat_angle(out[..., 3:7], z1[..., 3:7]).max()) < 1e-8
    # the mid point of the flow is the mid point of the geodesic
    half = euler_step(z0, u, 0.5)
    assert torch.allclose(half, geodesic(z0, z1, torch.full((3,), 0.5, dtype=DT)), atol=1e-10)
    with pytest.raises(ValueError, match="steps must be a positive int"):
        integrate(lambda z, t: u, z0, steps=0)


def test_zero_field_leaves_state_unchanged():
    z0 = _state(2, 3, 2)
    assert torch.allclose(integrate(lambda z, t: torch.zeros(*z.shape[:-1], 7, dtype=DT), z0, steps=5), z0)


# ------------------------------------------------------------------ priors
def test_priors_have_the_intended_statistics():
    norm = Normalizer((0.1, 0.0, 0.2), 0.04)
    n, T = 4000, 2
    ee = g.make_pose(torch.tensor([[0.3, -0.1, 0.25]], dtype=DT),
                     g.quat_exp(torch.tensor([[0.0, 2.0, 0.5]], dtype=DT))).expand(n, 7)
    grip = torch.full((n,), -1.0, dtype=DT)
    gen = torch.Generator().manual_seed(0)
    cfg = PriorConfig("pose", pos_std=0.05, rot_std=0.2, grip_std=0.3)
    z = sample_prior(cfg, norm, ee, grip, T, generator=gen)
    world_pos = norm.to_world("position", z[..., :3])
    assert torch.allclose(world_pos.mean((0, 1)), ee[0, :3], atol=0.004)
    assert torch.allclose(world_pos.std((0, 1)), torch.full((3,), 0.05, dtype=DT), rtol=0.05)
    rv = g.quat_log(g.quat_mul(g.quat_conj(ee[:, None, 3:]).expand(n, T, 4), z[..., 3:7]))
    assert torch.allclose(rv.std((0, 1)), torch.full((3,), 0.2, dtype=DT), rtol=0.05)
    assert abs(float(z[..., 7].mean()) + 1) < 0.02 and abs(float(z[..., 7].std()) - 0.3) < 0.02
    std = sample_prior(PriorConfig("standard"), norm, ee, grip, T, generator=gen)
    assert torch.allclose(std[..., :3].mean((0, 1)), torch.zeros(3, dtype=DT), atol=0.05)
    assert torch.allclose(std[..., :3].std((0, 1)), torch.ones(3, dtype=DT), rtol=0.05)
    assert abs(float(std[..., 7].std()) - 1) < 0.05
    # mixture: the world image of its samples is the world Gaussian, whatever frame was drawn
    frames = g.make_pose(torch.randn(5, 3, dtype=DT, generator=gen) * 0.1,
                         g.quat_exp(torch.randn(5, 3, dtype=DT, generator=gen)))
    center = torch.tensor([0.2, 0.1, 0.3, 1.0, 0.0, 0.0, 0.0], dtype=DT)
    mix = MixtureData(frames=frames, center=center, pos_std=0.08)
    zm = sample_prior(PriorConfig("mixture"), norm, ee, grip, T, generator=torch.Generator().manual_seed(3),
                      mixture=mix)
    local = torch.cat([norm.to_world("position", zm[..., :3]), zm[..., 3:7]], -1)
    spread = [float(norm.to_world("position", zm[..., :3]).std()) for _ in range(1)]
    assert spread[0] > 0.05  # frames differ, so the local samples form a wide mixture
    idx = torch.randint(5, (n,), generator=torch.Generator().manual_seed(3))  # same draw as inside
    world = g.to_world(local, frames[idx][:, None])
    assert torch.allclose(world[..., :3].mean((0, 1)), center[:3], atol=0.006)
    assert torch.allclose(world[..., :3].std((0, 1)), torch.full((3,), 0.08, dtype=DT), rtol=0.06)


# ------------------------------------------------------------------ logvar targets
def test_logvar_targets_recover_known_per_time_variance():
    gen = torch.Generator().manual_seed(0)
    n_demo, S = 400, 20
    prog = (torch.arange(S, dtype=DT) + 1) / S
    pos_std = 0.01 + 0.04 * prog  # grows along the skill
    rot_std = 0.3 - 0.25 * prog  # shrinks along the skill
    pos = torch.randn(n_demo, S, 3, dtype=DT, generator=gen) * pos_std[None, :, None]
    rot = g.quat_exp(torch.randn(n_demo, S, 3, dtype=DT, generator=gen) * rot_std[None, :, None])
    poses = torch.cat([pos, rot], -1).reshape(-1, 7)
    demo = torch.arange(n_demo).repeat_interleave(S)
    table = variance_table(poses, prog.repeat(n_demo), demo)
    assert table.n_steps == S  # demos of one length are aligned as they are: one row per action
    var = table.logvar.exp()
    assert torch.allclose(var[:, :3].sqrt(), pos_std[:, None].expand(S, 3), rtol=0.12)
    assert torch.allclose(var[:, 3:].sqrt(), rot_std[:, None].expand(S, 3), rtol=0.12)
    assert torch.allclose(table.lookup(prog), table.logvar, atol=1e-9)
    two = grouped(table.logvar)
    assert two.shape == (S, 2)
    assert torch.allclose(two[:, 0].exp(), var[:, :3].mean(-1))


def _smooth_demos(n_demo: int, lengths: list[int], std_of, seed: int = 0):
    """Demos whose local position is a fixed path plus std_of(progress) * eps_d, eps_d one
    standard normal 3-vector per demo: the variance across demos at progress p is std_of(p)^2
    whatever each demo's length."""
    gen = torch.Generator().manual_seed(seed)
    poses, prog, demo = [], [], []
    for d in range(n_demo):
        S = lengths[d % len(lengths)]
        p = (torch.arange(S, dtype=DT) + 1) / S
        eps = torch.randn(3, dtype=DT, generator=gen)
        path = torch.stack([0.3 * p, 0.1 * torch.sin(3 * p), 0.2 - 0.1 * p], -1)
        pos = path + std_of(p)[:, None] * eps
        poses.append(torch.cat([pos, g.quat_exp(torch.zeros(S, 3, dtype=DT))], -1))
        prog.append(p)
        demo.append(torch.full((S,), d))
    return torch.cat(poses), torch.cat(prog), torch.cat(demo)


def test_logvar_targets_align_demos_of_different_lengths():
    std_of = lambda p: 0.01 + 0.03 * p  # noqa: E731
    poses, prog, demo = _smooth_demos(300, [16, 20, 25], std_of)
    table = variance_table(poses, prog, demo)
    assert table.n_steps == 20  # the median length
    grid = (torch.arange(20, dtype=DT) + 1) / 20
    assert torch.allclose(table.logvar.exp()[:, :3].sqrt(), std_of(grid)[:, None].expand(20, 3), rtol=0.1)


def test_logvar_targets_keep_a_sharp_drop():
    # demos spread 5 cm apart until halfway, then converge to within 2 mm (a grasp): the
    # per-step targets drop within one aligned step, as a Gaussian per time step does
    std_of = lambda p: torch.where(p <= 0.5, 0.05, 0.002)  # noqa: E731
    poses, prog, demo = _smooth_demos(200, [30], std_of)
    std = variance_table(poses, prog, demo).logvar.exp()[:, 0].sqrt()
    assert std.shape == (30,)
    assert (std[:15] > 0.04).all() and (std[15:] < 0.003).all()


def test_logvar_targets_need_two_demos():
    poses, prog, demo = _smooth_demos(1, [10], lambda p: 0.01 + 0 * p)
    with pytest.raises(ValueError, match="at least 2 demos"):
        variance_table(poses, prog, demo)


# ------------------------------------------------------------------ ACPL
def test_acpl_frame_axes():
    obj = g.make_pose(torch.tensor([[0.1, 0.2, 0.05]], dtype=DT), g.quat_exp(torch.tensor([[0.4, 0.2, 1.0]], dtype=DT)))
    ee = torch.tensor([[0.4, 0.6, 0.5]], dtype=DT)
    f = g.acpl_frame(obj, ee)
    R = g.quat_to_matrix(f[:, 3:])[0]
    horiz = torch.tensor([0.3, 0.4, 0.0], dtype=DT) / 0.5
    assert torch.allclose(R[:, 0], horiz, atol=1e-12)
    assert torch.allclose(R[:, 2], torch.tensor([0.0, 0.0, 1.0], dtype=DT), atol=1e-12)
    assert torch.allclose(f[0, :3], obj[0, :3])
    assert abs(float(torch.det(R)) - 1) < 1e-12


# ------------------------------------------------------------------ training and checkpoints
def synthetic_samples(n=256, T=4, seed=0, mean=(0.3, -0.2, 0.1), std=(0.02, 0.01, 0.03), rot_std=0.1):
    """A stream dataset whose chunks are i.i.d. Gaussian poses with known mean and std."""
    gen = torch.Generator().manual_seed(seed)
    m = torch.tensor(mean, dtype=DT)
    s = torch.tensor(std, dtype=DT)
    q_mean = g.quat_exp(torch.tensor([0.2, -0.3, 0.4], dtype=DT))
    pos = m + s * torch.randn(n, T, 3, dtype=DT, generator=gen)
    quat = g.quat_mul(q_mean.expand(n, T, 4), g.quat_exp(rot_std * torch.randn(n, T, 3, dtype=DT, generator=gen)))
    obs = g.make_pose(torch.zeros(n, 3, dtype=DT) + m, q_mean.expand(n, 4))
    prog = ((torch.arange(T, dtype=DT) + 1) / T).expand(n, T)
    return StreamSamples(
        obs=obs, chunk=torch.cat([pos, quat], -1), gripper=torch.ones(n, T, dtype=DT), progress=prog.clone(),
        gripper_now=torch.ones(n, dtype=DT), frame=g.identity_pose(n, dtype=DT),
        context=torch.zeros(n, 0, 7, dtype=DT), demo=torch.arange(n), step=torch.zeros(n, dtype=torch.long),
    ), m, s, q_mean


TINY = StreamConfig(horizon=4, net=NetConfig(kind="mlp", hidden=128, layers=3),
                    prior=PriorConfig("pose", pos_std=0.05, rot_std=0.3))


@pytest.mark.slow
def test_trained_stream_matches_a_known_gaussian():
    # 1000 steps: every statistic below is as close to its target as after 3000 (std within
    # 15% of the target's, the mean rotation 0.007 rad off)
    torch.set_num_threads(1)
    samples, m, s, q_mean = synthetic_samples()
    model = train_stream(samples, TINY, TrainConfig(steps=1000, batch=256, lr=3e-3, ema=0.95),
                         frame="f", skill=0, task="toy")
    n = 2000
    obs = samples.obs[:1].expand(n, 7)
    z1, _ = model.sample(obs, torch.ones(n, dtype=DT), steps=20, generator=torch.Generator().manual_seed(5))
    poses, _ = model.to_local_poses(z1)
    pos = poses[..., :3].reshape(-1, 3)
    assert torch.allclose(pos.mean(0), m, atol=0.006), pos.mean(0)
    assert torch.allclose(pos.std(0), s, rtol=0.35, atol=0.004), pos.std(0)
    rv = g.quat_log(g.quat_mul(g.quat_conj(q_mean).expand(n * 4, 4), poses[..., 3:].reshape(-1, 4)))
    assert float(rv.mean(0).norm()) < 0.02  # the mean rotation, radians
    assert torch.allclose(rv.std(0), torch.full((3,), 0.1, dtype=DT), rtol=0.3), rv.std(0)  # from a prior of 0.3


def test_nan_in_data_raises_a_clear_error():
    samples, *_ = synthetic_samples(n=16)
    samples.chunk[3, 1, 0] = float("nan")
    with pytest.raises(TrainingError, match=r"stream toy/skill0/f: training data field 'chunk' holds NaN"):
        train_stream(samples, TINY, TrainConfig(steps=2), frame="f", skill=0, task="toy")


def test_save_load_round_trip_is_bit_identical(tmp_path):
    samples, *_ = synthetic_samples(n=32)
    for cfg in (TINY, StreamConfig(horizon=4, net=NetConfig(down_dims=(8, 16), groups=4),
                                   logvar_dims=2, prior=PriorConfig("mixture"))):
        model = train_stream(samples, cfg, TrainConfig(steps=3, batch=8), frame="f", skill=1, task="toy")
        path = save_stream(model, tmp_path / f"{cfg.net.kind}.safetensors")
        back = load_stream(path)
        assert (back.frame, back.skill, back.task, back.cfg) == ("f", 1, "toy", cfg)
        assert back.norm == model.norm
        obs, grip = samples.obs[:5], samples.gripper_now[:5]
        out_a = model.sample(obs, grip, steps=3, generator=torch.Generator().manual_seed(0))
        out_b = back.sample(obs, grip, steps=3, generator=torch.Generator().manual_seed(0))
        assert torch.equal(out_a[0], out_b[0]) and torch.equal(out_a[1].logvar, out_b[1].logvar)


def test_corrupt_and_mismatched_checkpoints_give_clear_errors(tmp_path):
    samples, *_ = synthetic_samples(n=16)
    model = build_stream(samples, TINY, frame="f", skill=0, task="toy")
    path = save_stream(model, tmp_path / "s.safetensors")
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="broken.safetensors"):
        load_stream(broken)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_stream(tmp_path / "missing.safetensors")
    from safetensors.torch import save_file
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="other.safetensors: carries no msgbench_sha256"):
        load_stream(tmp_path / "other.safetensors")  # not a msgbench checkpoint: it cannot be verified

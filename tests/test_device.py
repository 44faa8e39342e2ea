"""The policy follows its inputs' device (docs/design.md, "Devices").

Every tensor that ``msgbench/compose`` and ``msgbench/policy`` create says where it lives:
a factory call (``torch.zeros``, ``torch.tensor``, ..., and the project's draws
``rng.randn`` / ``rng.randint``) names ``device=``, or carries a trailing ``# cpu: <why>``
comment for a deliberate CPU tensor (a draw on an episode's CPU generator, index
bookkeeping). Tensors derived from an input (``x.new_zeros``, ``torch.zeros_like``) follow
it by themselves and are not checked. No GPU here: the check is static, and the
behavioural tests run the CPU in both dtypes, the building blocks on the ``meta`` device
(no data, but devices are checked), and a CUDA device where there is one.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest
import torch

import msgbench.geometry as g
from msgbench.compose import ComposeConfig, GaussianPrior, MixturePrior, compose, from_stream_model, kernels
from msgbench.compose.policy import MSGPolicy
from msgbench.compose.scores import PriorScores, PriorStats, pad_components
from msgbench.compose.weights import Weighting, WeightInputs
from msgbench.policy import rng
from msgbench.policy.flow import time_grid
from msgbench.policy.network import NetConfig
from msgbench.policy.priors import PriorConfig, sample_prior
from msgbench.policy.single import SingleStreamPolicy
from msgbench.policy.stream import StreamConfig
from msgbench.policy.train import build_stream
from tests.test_policy_parts import synthetic_samples

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("msgbench/compose", "msgbench/policy")
# torch functions that make a tensor from sizes or Python data: without device= it is a CPU tensor
FACTORIES = frozenset({
    "zeros", "ones", "full", "empty", "empty_strided", "arange", "range", "linspace", "logspace", "eye",
    "tensor", "as_tensor", "asarray", "from_numpy", "scalar_tensor", "randn", "rand", "randint", "randperm",
    "normal", "bernoulli", "multinomial", "tril_indices", "triu_indices",
})
RNG_DRAWS = frozenset({"randn", "randint"})  # msgbench.policy.rng: drawn on CPU generators, moved to device=
EXEMPT = re.compile(r"#\s*cpu:\s*(.*)$")
MAX_EXEMPTIONS = 12  # deliberate CPU tensors stay few; raise only with a reason at each new one


def _sources() -> list[Path]:
    files = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).glob("*.py"))
    assert files, f"no sources under {PACKAGES}"
    return files


def _exemptions(text: str) -> dict[int, str]:
    """Line -> the reason of its ``# cpu:`` comment."""
    out = {}
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT and (m := EXEMPT.search(tok.string)):
            out[tok.start[0]] = m.group(1).strip()
    return out


def _aliases(tree: ast.Module) -> tuple[set[str], set[str], list[tuple[int, str]]]:
    """Names bound to torch and to msgbench.policy.rng, and imports that would hide a factory
    behind a bare name (``from torch import zeros``)."""
    torch_names, rng_names, hidden = set(), set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "torch":
                    torch_names.add(a.asname or "torch")
                elif a.name == "msgbench.policy.rng" and a.asname:
                    rng_names.add(a.asname)
        elif isinstance(node, ast.ImportFrom):
            for a in node.names:
                if node.module == "torch" and a.name in FACTORIES:
                    hidden.append((node.lineno, f"from torch import {a.name}"))
                elif node.module == "msgbench.policy" and a.name == "rng":
                    rng_names.add(a.asname or "rng")
                elif node.module == "msgbench.policy.rng" and a.name in RNG_DRAWS:
                    hidden.append((node.lineno, f"from msgbench.policy.rng import {a.name}"))
    return torch_names, rng_names, hidden


def _device_problem(call: ast.Call) -> str | None:
    """Why this factory call does not say its device, or None where it does."""
    for kw in call.keywords:
        if kw.arg is None:
            return "device hidden in **kwargs"
        if kw.arg == "device":
            value = kw.value
            if isinstance(value, ast.Constant) and value.value is None:
                return "device=None"
            if isinstance(value, ast.Constant) and value.value == "cpu" or (
                    isinstance(value, ast.Call) and isinstance(value.func, ast.Attribute)
                    and value.func.attr == "device" and value.args
                    and isinstance(value.args[0], ast.Constant) and value.args[0].value == "cpu"):
                return "a fixed CPU device"
            return None
    return "no device="


def factory_calls(path: Path) -> tuple[list[tuple[int, str, str]], dict[int, str], set[int]]:
    """(line, call, problem) of every factory call of ``path`` that does not name a device
    and is not exempted, the file's exemptions, and the lines of every factory call."""
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text, filename=str(path))
    exempt = _exemptions(text)
    torch_names, rng_names, hidden = _aliases(tree)
    bad = [(line, what, "imported as a bare name") for line, what in hidden]
    lines: set[int] = set()
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)):
            continue
        owner, name = node.func.value.id, node.func.attr
        if not (owner in torch_names and name in FACTORIES or owner in rng_names and name in RNG_DRAWS):
            continue
        span = range(node.lineno, (node.end_lineno or node.lineno) + 1)
        lines.update(span)
        problem = _device_problem(node)
        if problem is None:
            continue
        if any(exempt.get(n) for n in span):  # a commented, deliberate CPU tensor
            continue
        bad.append((node.lineno, f"{owner}.{name}(...)", problem))
    return sorted(bad), exempt, lines


def test_every_factory_call_names_its_device():
    offences = []
    for path in _sources():
        bad, _, _ = factory_calls(path)
        rel = path.relative_to(ROOT)
        offences += [f"{rel}:{line}: {call}: {problem}" for line, call, problem in bad]
    assert not offences, (
        "tensors made without device= (follow an input: device=x.device, x.new_zeros(...), "
        "torch.zeros_like(x); or, for a deliberate CPU tensor, a trailing '# cpu: <why>'):\n"
        + "\n".join(offences))


def test_cpu_exemptions_are_few_justified_and_on_factory_calls():
    found, problems = [], []
    for path in _sources():
        _, exempt, lines = factory_calls(path)
        rel = path.relative_to(ROOT)
        for line, why in sorted(exempt.items()):
            found.append(f"{rel}:{line}")
            if not why:
                problems.append(f"{rel}:{line}: '# cpu:' without a reason")
            if line not in lines:
                problems.append(f"{rel}:{line}: '# cpu:' on a line with no factory call")
    assert not problems, "\n".join(problems)
    assert len(found) <= MAX_EXEMPTIONS, f"{len(found)} CPU exemptions: {', '.join(found)}"


def test_the_check_sees_what_it_must(tmp_path):
    """The scanner itself: it flags each way of leaving the device out, and nothing else."""
    src = tmp_path / "sample.py"
    src.write_text(
        "import torch\n"
        "import torch as th\n"
        "from msgbench.policy import rng\n"
        "a = torch.zeros(3)\n"  # 4
        "b = th.arange(3, dtype=torch.long)\n"  # 5
        "c = torch.tensor([1.0], device=x.device)\n"
        "d = torch.zeros_like(x)\n"
        "e = x.new_zeros(3)\n"
        "f = rng.randn(2, 7, generator=gen)\n"  # 9
        "h = rng.randint(4, (2,), generator=gen, device=x.device)\n"
        "i = torch.ones(2, device='cpu')\n"  # 11
        "j = torch.ones(2, device=None)\n"  # 12
        "k = torch.ones(2, **kw)\n"  # 13
        "m = torch.arange(4)  # cpu: index bookkeeping\n"
        "n = torch.full(\n    (2,), 1.0)  # cpu: spans lines\n"
        "o = torch.eye(3, device=torch.device('cpu'))\n"  # 17
    )
    bad, exempt, _ = factory_calls(src)
    assert [line for line, _, _ in bad] == [4, 5, 9, 11, 12, 13, 17]
    assert exempt == {14: "index bookkeeping", 16: "spans lines"}
    hidden = tmp_path / "hidden.py"
    hidden.write_text("from torch import zeros\nfrom msgbench.policy.rng import randn\n")
    assert [p for _, _, p in factory_calls(hidden)[0]] == ["imported as a bare name"] * 2


# ---------------------------------------------------------------- behaviour: inputs' dtype and device

MLP = NetConfig(kind="mlp", hidden=32, layers=2)
CFG = StreamConfig(net=MLP)


def _stream(frame: str, skill: int, seed: int, cfg: StreamConfig = CFG):
    torch.manual_seed(seed)
    samples, *_ = synthetic_samples(n=24, T=cfg.horizon, seed=seed)
    return build_stream(samples, cfg, frame=frame, skill=skill, task="toy")


def _inputs(dtype: torch.dtype, device: torch.device | str = "cpu"):
    ee = g.make_pose(torch.tensor([[0.0, 0.0, 0.3], [0.05, 0.0, 0.25]], dtype=torch.float64),
                     g.quat_exp(torch.tensor([[3.0, 0.0, 0.0], [2.9, 0.1, 0.0]], dtype=torch.float64)))
    cube = g.make_pose(torch.tensor([[0.1, 0.05, 0.02], [0.0, 0.1, 0.0]], dtype=torch.float64),
                       g.quat_exp(torch.tensor([[0.0, 0.0, 0.7], [0.1, 0.0, 0.2]], dtype=torch.float64)))
    held = {"EE": ee.clone(), "cube": cube}
    grip = torch.tensor([1.0, -1.0], dtype=torch.float64)
    to = lambda x: x.to(device=device, dtype=dtype)  # noqa: E731
    return to(ee), {n: to(p) for n, p in held.items()}, to(grip)


def _skills():
    mix = StreamConfig(net=MLP, prior=PriorConfig("mixture"))
    std = StreamConfig(net=MLP, prior=PriorConfig("standard"))
    return [[_stream("EE", 0, 0), _stream("cube", 0, 1)],  # pose prior, composed
            [_stream("cube", 1, 2, mix), _stream("EE", 1, 3, mix)],  # mixture prior, composed
            [_stream("cube", 2, 4, std)]]  # one stream: straight through


def _check_chunk(chunk, ee: torch.Tensor) -> None:
    tensors = {"poses": chunk.poses, "gripper": chunk.gripper, "progress": chunk.progress}
    if chunk.diagnostics is not None:
        tensors.update(chunk.diagnostics.tensors())
    for name, t in tensors.items():
        assert t.device == ee.device, f"{name} on {t.device}, inputs on {ee.device}"
        assert t.dtype == ee.dtype, f"{name} in {t.dtype}, inputs in {ee.dtype}"
    for name in ("poses", "gripper", "progress"):  # diagnostics are NaN in rows a skill did not compose
        assert torch.isfinite(tensors[name]).all(), name


CASES = [("flow", "exponential", 1), ("mcmc", "logvar_2d", 1), ("ensemble", "logvar_6d", 1),
         ("flow", "particle_2d", 3), ("mcmc_matched_steps", "constant", 1)]


def _policy_outputs(device, dtype, skills, composer, weighting, K, impl="fused"):
    ee, held, grip = _inputs(dtype, device)
    starts = ee[:1].expand(4, 7).clone().cpu()  # the demos' start poses stay where they were loaded
    cfg = ComposeConfig(composer, weighting=weighting, particles=K, steps=2)
    policy = MSGPolicy(skills, cfg, seed=1, start_poses=starts, impl=impl)
    policy.reset([5, 6])
    chunks = [policy.predict(ee, held, grip, skill=torch.tensor(s)) for s in ([0, 1], [2, 0], [1, 1])]
    return ee, chunks


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("composer,weighting,K", CASES)
def test_msg_policy_outputs_keep_the_inputs_dtype_and_device(dtype, composer, weighting, K):
    ee, chunks = _policy_outputs("cpu", dtype, _skills(), composer, weighting, K)
    for chunk in chunks:
        _check_chunk(chunk, ee)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_single_stream_policy_and_compose_keep_the_inputs_dtype_and_device(dtype):
    ee, held, grip = _inputs(dtype)
    skills = _skills()
    policy = SingleStreamPolicy([skills[0][1], skills[1][0], skills[2][0]], steps=2)
    policy.reset([3, 4])
    _check_chunk(policy.predict(ee, held, grip, skill=torch.tensor([2, 1])), ee)
    streams = [from_stream_model(m, held[m.frame], g.to_local(ee, held[m.frame]), grip) for m in skills[0]]
    fixed = torch.tensor([0.3, 0.7])  # fixed weights, made on the CPU as a user would
    for impl in ("fused", "reference"):
        for weighting, matched in [(None, True), (fixed, True), ([0.4, 0.6], False)]:
            out = compose(streams, weighting, ComposeConfig("mcmc", weighting="logvar_6d", steps=2,
                                                            sample_matching=matched),
                          impl=impl, generator=torch.Generator().manual_seed(0))
            for name in ("state", "progress", "weights", "stream_samples"):
                t = getattr(out, name)
                assert t.device == ee.device and t.dtype == dtype, (impl, name, t.device, t.dtype)


def test_building_blocks_follow_the_meta_device():
    """Meta tensors carry shape, dtype and device but no data, and torch refuses to mix them with
    CPU tensors in most ops: a block that makes a CPU tensor inside fails here or answers on the
    CPU. Whatever reads data (pose validation, ``bool()`` checks) cannot run on meta, so
    ``predict`` and ``compose`` as a whole are checked on the CPU above and on CUDA below."""
    meta = torch.device("meta")
    skills = _skills()
    ee, _, grip = _inputs(torch.float64)
    ee, grip = ee.to(meta), grip.to(meta)
    gens = rng.EpisodeGenerators.seeded(0, [1, 2])
    zeros = lambda *shape: torch.zeros(*shape, dtype=torch.float64, device=meta)  # noqa: E731
    model = skills[0][0].to(meta)  # its normaliser, variance table and mixture stay plain CPU data
    outs = {
        "GaussianPrior.sample": GaussianPrior(zeros(2, 16, 8), 1.0, 0.2, 0.3).sample(3, gens, quat=kernels),
        "GaussianPrior.world_std": GaussianPrior(zeros(2, 16, 8), 1.0, 0.2, 0.3).world_std(model.norm),
        "MixturePrior.sample": MixturePrior(zeros(2, 4, 16, 8), 1.0, 0.2, 0.3).sample(3, gens, quat=kernels),
        "sample_prior pose": sample_prior(PriorConfig("pose"), model.norm, ee, grip, 16, generator=gens),
        "sample_prior standard": sample_prior(PriorConfig("standard"), model.norm, ee, grip, 16, generator=gens),
        "rng.randint": rng.randint(5, (2, 3), generator=gens, device=meta),
        "kernels.quat_mul": kernels.quat_mul(ee[:, 3:], ee[:, 3:]),
        "kernels.left_matrix": kernels.left_matrix(ee[:, 3:]),
        "time_grid": time_grid(3, device=meta),
        "StreamModel.sample": model.sample(ee, grip, steps=2, generator=gens)[0],
        "StreamModel.forward_heads": model.forward_heads(zeros(2, 16, 8), 1.0, model.condition(ee, grip))[0],
    }
    means, mask = pad_components([zeros(1, 3, 1, 8), zeros(1, 2, 1, 8)], dim=1)  # (B, M, T, F, 8)
    outs["pad_components mask"] = mask
    stats = PriorStats(means.permute(0, 2, 3, 1, 4)[:, None], mask, zeros(2, 3), True)
    scores = PriorScores(stats, (0.1, 0.2, 0.3), torch.float64)
    outs["PriorScores (mixture)"] = scores(zeros(1, 1, 1, 1, 8), zeros(1, 1, 1, 2, 7), 0.5, scores.scale(0.5))
    fixed = Weighting("fixed", fixed=torch.tensor([0.3, 0.7]))  # given on the CPU
    outs["fixed weights"] = fixed(WeightInputs(progress=zeros(1, 1, 1, 2)), 2)[0]
    assert {name: t.device for name, t in outs.items() if t.device != meta} == {}


CUDA = pytest.mark.skipif(not torch.cuda.is_available(),
                          reason="needs a CUDA device (torch.cuda.is_available() is False here); "
                                 "the CPU checks above and the static check still run")


@CUDA
@pytest.mark.parametrize("composer,weighting,K", CASES)
def test_msg_policy_on_cuda_equals_the_cpu_noise_for_noise(composer, weighting, K):
    """On a GPU: outputs on the inputs' CUDA device; the draws are the CPU generators' (moved),
    so a float64 call gives the CPU's chunk up to kernel rounding."""
    skills = _skills()
    ee_c, cpu = _policy_outputs("cpu", torch.float64, skills, composer, weighting, K)
    gpu_skills = [[m.to("cuda") for m in s] for s in skills]
    ee_g, gpu = _policy_outputs("cuda", torch.float64, gpu_skills, composer, weighting, K)
    for a, b in zip(cpu, gpu):
        _check_chunk(b, ee_g)
        assert torch.allclose(a.poses, b.poses.cpu(), atol=1e-6), (a.poses - b.poses.cpu()).abs().max()

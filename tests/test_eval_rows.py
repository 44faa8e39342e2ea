"""Networks over fixed row blocks (policy.stream.EVAL_ROWS): a row's output is the same
whatever rows are beside it, in float32, bit for bit; without blocks it is not."""

import pytest
import torch

import msgbench.policy.stream as stream_module
from msgbench.policy.network import NetConfig, UNet1D


def _outputs(net, x, t, c, rows):
    with torch.no_grad():
        return stream_module._in_blocks(net, x, t, c, rows)


@pytest.fixture(scope="module")
def data():
    torch.manual_seed(0)
    net = UNet1D(10, 7, 32, NetConfig()).eval()
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(70, 16, 10, generator=gen)
    return net, x, torch.rand(70, generator=gen), torch.randn(70, 32, generator=gen)


@pytest.mark.parametrize("rows", [8, 32])
def test_blocks_make_a_rows_output_independent_of_its_batch(data, rows):
    net, x, t, c = data
    full = _outputs(net, x, t, c, rows)
    for subset in ([0], [3], [5, 6, 7, 8], list(range(21)), list(range(33, 70)), [69]):
        assert torch.equal(_outputs(net, x[subset], t[subset], c[subset], rows), full[subset]), subset


def test_without_blocks_float32_rows_depend_on_their_batch(data):
    """What the blocks are for: the check above can fail (if this ever stops holding, the
    blocks' reason is gone and docs/evaluation.md should say so)."""
    net, x, t, c = data
    full = _outputs(net, x, t, c, None)
    apart = [not torch.equal(_outputs(net, x[s], t[s], c[s], None), full[s]) for s in ([0], [3], [5, 6, 7, 8])]
    assert any(apart)


def test_a_stream_uses_the_blocks_out_of_training_only(monkeypatch):
    from msgbench.policy.train import build_stream
    from tests.test_policy_parts import TINY, synthetic_samples

    model = build_stream(synthetic_samples(n=20)[0], TINY, frame="f", skill=0, task="toy")
    seen = []
    real = stream_module._in_blocks

    def spy(net, x, t, c, rows):
        seen.append(rows)
        return real(net, x, t, c, rows)

    monkeypatch.setattr(stream_module, "_in_blocks", spy)
    monkeypatch.setattr(stream_module, "EVAL_ROWS", 16)
    z = torch.randn(5, TINY.horizon, 8, dtype=torch.float64)
    z[..., 3:7] /= z[..., 3:7].norm(dim=-1, keepdim=True)
    cond = model.condition(torch.zeros(5, 7, dtype=torch.float64).index_fill(1, torch.tensor([3]), 1.0),
                           torch.ones(5, dtype=torch.float64))
    model.train()(z, torch.full((5,), 0.5, dtype=torch.float64), cond)
    assert seen == [None, None]
    model.eval()(z, torch.full((5,), 0.5, dtype=torch.float64), cond)
    model.forward_heads(z, torch.full((5,), 0.5, dtype=torch.float64), cond)
    assert seen[2:] == [16, 16, 16]

"""The float64 convolution as one matrix product (policy/network.py:Conv1d): torch's
convolution to rounding, a row's output independent of the rows beside it to rounding,
float32 untouched."""

import pytest
import torch
import torch.nn.functional as F

from msgbench.policy.network import Conv1d, NetConfig, UNet1D


@pytest.mark.parametrize("cin,cout,kernel,stride,pad", [(8, 64, 5, 1, 2), (64, 64, 3, 2, 1), (128, 64, 1, 1, 0),
                                                        (7, 5, 4, 3, 0)])
def test_the_float64_product_is_torchs_convolution(cin, cout, kernel, stride, pad):
    torch.manual_seed(0)
    conv = Conv1d(cin, cout, kernel, stride=stride, padding=pad).double()
    x = torch.randn(6, cin, 16, dtype=torch.float64)
    want = F.conv1d(x, conv.weight, conv.bias, stride=stride, padding=pad)
    got = conv(x)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    conv.bias = None
    torch.testing.assert_close(conv(x), F.conv1d(x, conv.weight, None, stride=stride, padding=pad), rtol=0, atol=1e-12)


def test_float32_keeps_torchs_kernel():
    torch.manual_seed(0)
    conv = Conv1d(8, 16, 5, padding=2)
    x = torch.randn(3, 8, 16)
    assert torch.equal(conv(x), F.conv1d(x, conv.weight, conv.bias, padding=2))


def test_a_rows_output_hardly_depends_on_the_rows_beside_it():
    """The default UNet in float64: each row alone against the same row inside batches of
    2, 7 and 30. The matrix products (the convolutions here, and the linear layers with
    torch's own convolution too) round a row by about 4e-15 differently with the rows
    beside it, which episodes do not grow to a visible difference (test_batched_eval); in
    float32 it is about 1e-7, which they do (docs/evaluation.md)."""
    torch.manual_seed(0)
    net = UNet1D(8, 8, 20, NetConfig()).double().eval()
    x, t, c = torch.randn(30, 16, 8, dtype=torch.float64), torch.rand(30, dtype=torch.float64), \
        torch.randn(30, 20, dtype=torch.float64)
    with torch.no_grad():
        alone = torch.cat([net(x[i:i + 1], t[i:i + 1], c[i:i + 1]) for i in range(30)])
        for n in (2, 7, 30):
            batched = torch.cat([net(x[i:i + n], t[i:i + n], c[i:i + n]) for i in range(0, 30, n)])
            assert float((batched - alone).abs().max()) < 1e-13, n

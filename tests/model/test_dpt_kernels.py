"""The CPU-inference rewrites of DPT steps equal the direct computation."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import model.dpt as dpt
from model.dpt import DPT, upsample2x
from model.dpt_kernels import small_conv3x3, small_output, upsample_conv3x3, use_fast_path


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize(("b", "c", "o", "h", "w"),
                         [(1, 8, 5, 4, 6), (2, 16, 8, 5, 3), (1, 4, 3, 1, 7), (1, 64, 32, 6, 9)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_upsample_conv3x3_equals_conv_of_upsampled(b: int, c: int, o: int, h: int, w: int, with_bias: bool) -> None:
    g = torch.Generator().manual_seed(h * 100 + w)
    x = torch.randn(b, c, h, w, generator=g, dtype=torch.float64)
    weight = torch.randn(o, c, 3, 3, generator=g, dtype=torch.float64)
    bias = torch.randn(o, generator=g, dtype=torch.float64) if with_bias else None
    ref = F.conv2d(upsample2x(x), weight, bias, padding=1)
    out = upsample_conv3x3(x, weight, bias)
    assert out.shape == ref.shape
    assert _rel(out, ref) < 1e-12
    assert out.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize(("h", "w", "stride"), [(10, 14, 2), (11, 15, 2), (5, 7, 1), (1, 1, 2)])
def test_small_conv3x3_equals_conv2d(h: int, w: int, stride: int) -> None:
    g = torch.Generator().manual_seed(h + w)
    x = torch.randn(2, 6, h, w, generator=g, dtype=torch.float64)
    weight = torch.randn(5, 6, 3, 3, generator=g, dtype=torch.float64)
    bias = torch.randn(5, generator=g, dtype=torch.float64)
    for b in (bias, None):
        ref = F.conv2d(x, weight, b, stride=stride, padding=1)
        assert _rel(small_conv3x3(x, weight, b, stride=stride), ref) < 1e-12


def test_fast_path_only_for_cpu_float32_inference_of_wide_layers() -> None:
    x = torch.zeros(1, 64, 4, 4)
    with torch.inference_mode():
        assert use_fast_path(x, in_channels=64)
        assert not use_fast_path(x, in_channels=32)
        assert not use_fast_path(x.double(), in_channels=64)
    with torch.enable_grad():
        assert not use_fast_path(x, in_channels=64)  # gradients take the direct path
    assert small_output(torch.zeros(1, 1, 10, 14), stride=2)  # 5 x 7 = 35 positions
    assert not small_output(torch.zeros(1, 1, 24, 32), stride=2)  # 12 x 16 = 192


def test_dpt_fast_and_direct_paths_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    net = DPT(token_dims=(32, 24, 24, 24), layer_dims=(16, 32, 64, 256), feature_dim=64, last_dim=16,
              num_channels=4).eval()
    grid = (3, 5)  # the deepest layer's stride-2 conv then has 2 x 3 outputs: the GEMM path
    tokens = [torch.randn(2, 15, d) for d in (32, 24, 24, 24)]
    calls = {"upconv": 0, "small": 0}
    real_up, real_small = dpt.upsample_conv3x3, dpt.small_conv3x3

    def count_up(*a, **kw):  # noqa: ANN002, ANN003, ANN202
        calls["upconv"] += 1
        return real_up(*a, **kw)

    def count_small(*a, **kw):  # noqa: ANN002, ANN003, ANN202
        calls["small"] += 1
        return real_small(*a, **kw)

    monkeypatch.setattr(dpt, "upsample_conv3x3", count_up)
    monkeypatch.setattr(dpt, "small_conv3x3", count_small)
    with torch.inference_mode():
        fast = net(tokens, grid=grid)
    assert calls == {"upconv": 1, "small": 1}
    monkeypatch.setattr(dpt, "use_fast_path", lambda *a, **kw: False)
    with torch.inference_mode():
        direct = net(tokens, grid=grid)
    assert fast.shape == direct.shape == (2, 4, 48, 80)
    assert _rel(fast, direct) < 1e-5
    assert calls == {"upconv": 1, "small": 1}  # the direct path called neither


def test_dpt_gradients_use_the_direct_path(monkeypatch: pytest.MonkeyPatch) -> None:
    net = DPT(token_dims=(32, 24, 24, 24), layer_dims=(16, 32, 64, 256), feature_dim=64, last_dim=16,
              num_channels=4)
    monkeypatch.setattr(dpt, "upsample_conv3x3", lambda *a, **kw: pytest.fail("fast path under autograd"))
    tokens = [torch.randn(1, 15, d, requires_grad=True) for d in (32, 24, 24, 24)]
    net(tokens, grid=(3, 5)).square().sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in tokens)

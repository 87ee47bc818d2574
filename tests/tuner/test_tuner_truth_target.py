"""The diagnostic ground-truth target (``tuning.target ground_truth``): the exact pointmap from depth, the losses on
it, and where the tuner reads the depth (the shared keyframe buffer)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ipc.keyframe_buffer import KeyframeBuffer, default_layout
from ipc.keyframe_reader import KeyframeReader
from tuner.config import TunerError, TuningConfig
from tuner.objective import NO_TRUTH, KeyframeData, Sample, consistency_losses, true_pointmap, truth_target
from tuner.worker import BufferKeyframes

H, W = 6, 8
FX, FY, CX, CY = 7.0, 6.0, 3.6, 2.4


def _plane_depth(n: tuple[float, float, float], d: float) -> torch.Tensor:
    """Depth ``[H, W]`` of the plane ``n·X = d`` (camera frame): along each pixel's ray ``r``, ``z = d / (n·r)``."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    nr = n[0] * (u - CX) / FX + n[1] * (v - CY) / FY + n[2]
    return (d / nr).to(torch.float32)


def test_true_pointmap_lies_on_the_surface_and_reprojects_to_its_pixel() -> None:
    n, d = (0.2, -0.1, 1.0), 2.0
    depth = _plane_depth(n, d)
    depth[1, 2] = 0.0  # no ground truth there
    X = true_pointmap(depth, [FX, FY, CX, CY]).double()
    assert X.shape == (H, W, 3)
    assert torch.isnan(X[1, 2]).all()
    ok = torch.isfinite(X).all(dim=-1)
    assert int(ok.sum()) == H * W - 1
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    Xo = X[ok]
    assert torch.allclose(Xo @ torch.tensor(n, dtype=torch.float64), torch.full((H * W - 1,), d, dtype=torch.float64),
                          atol=1e-5)  # on the plane
    assert torch.allclose(Xo[:, 2], depth.double()[ok], atol=1e-6)  # z is the depth
    assert torch.allclose(FX * Xo[:, 0] / Xo[:, 2] + CX, u[ok], atol=1e-4)  # projects back to its own pixel
    assert torch.allclose(FY * Xo[:, 1] / Xo[:, 2] + CY, v[ok], atol=1e-4)
    with pytest.raises(TunerError, match="ground-truth depth"):
        true_pointmap(depth, [float("nan"), FY, CX, CY])  # an uncalibrated keyframe (NaN intrinsics)


def test_truth_target_takes_the_fused_maps_scale_and_keeps_the_exact_shape() -> None:
    gt = true_pointmap(_plane_depth((0.0, 0.0, 1.0), 1.5), [FX, FY, CX, CY])
    fused = 0.4 * gt * (1.0 + 0.01 * torch.randn(H, W, 1, generator=torch.Generator().manual_seed(0)))
    t = truth_target(gt, fused)
    ratio = t.norm(dim=-1) / gt.norm(dim=-1)
    assert torch.allclose(ratio, ratio.flatten()[0].expand_as(ratio), atol=1e-6)  # one scale: the exact shape
    assert float(ratio.flatten()[0]) == pytest.approx(0.4, rel=0.02)  # the fused map's units


class _TableNet(torch.nn.Module):
    """A stand-in network: view 1's pointmap of a pair is looked up by its view-1 image (keyed by the image's
    constant value), so a test chooses exactly what the network predicts."""

    def __init__(self, table: dict[int, torch.Tensor]) -> None:
        super().__init__()
        self.table = table

    def new_prompt(self, n_tokens: int | None = None) -> torch.Tensor:
        return torch.zeros(1, n_tokens or 1, 2)

    def encode(self, img: torch.Tensor, *, prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return img, prompt

    def decode(self, f1, f2):  # noqa: ANN001, ANN201
        img, prompt = f1
        pts = self.table[round(float(img.mean()))][None] + 0.0 * prompt.sum()
        return SimpleNamespace(pts3d=pts, conf=torch.ones(pts.shape[:-1])), None


def _kf(i: int, gt: torch.Tensor, fused: torch.Tensor) -> KeyframeData:
    return KeyframeData(kf_id=i, image=torch.full((3, H, W), float(i)), pts=fused, conf=torch.ones(H, W), gt_pts=gt)


def test_losses_on_the_truth_are_zero_for_the_true_prediction_and_positive_otherwise() -> None:
    g = torch.Generator().manual_seed(1)
    truths = [true_pointmap(_plane_depth((0.1 * i, 0.0, 1.0), 1.0 + i), [FX, FY, CX, CY]) for i in range(4)]
    scale = 0.5  # the fused maps are in the network's units: half the metres
    fused = [scale * t * (1.0 + 0.2 * torch.rand(H, W, 1, generator=g)) for t in truths]  # wrong shapes
    kfs = [_kf(i, truths[i], fused[i]) for i in range(4)]
    sample = Sample(cur=kfs[3], prev=kfs[2], h1=kfs[0], h2=kfs[1])
    exact = {i: truth_target(truths[i], fused[i]) for i in range(4)}  # the truth in the fused map's units
    truth_cfg = TuningConfig(mode="full", target="ground_truth")
    prompt = torch.zeros(1, 1, 2, requires_grad=True)

    terms = consistency_losses(_TableNet(exact), prompt, sample, config=truth_cfg).floats()
    assert terms["local"] == pytest.approx(0.0, abs=1e-6) and terms["global"] == pytest.approx(0.0, abs=1e-6)
    # the fused target is not the truth: the same prediction has a local loss against it
    fused_terms = consistency_losses(_TableNet(exact), prompt, sample, config=TuningConfig(mode="full")).floats()
    assert fused_terms["local"] > 1e-3

    off = {i: exact[i] + 0.05 for i in range(4)}
    terms = consistency_losses(_TableNet(off), prompt, sample, config=truth_cfg).floats()
    assert terms["local"] == pytest.approx(0.15, rel=1e-4)  # per-pixel L1 of a 0.05 shift in x, y, z
    assert terms["global"] == pytest.approx(0.15, rel=1e-4)
    assert terms["total"] == pytest.approx(0.5 * 0.15 + 0.5 * 0.15, rel=1e-4)  # the same weights (λ = 0.5)

    no_gt = Sample(cur=kfs[3], prev=KeyframeData(kf_id=2, image=kfs[2].image, pts=fused[2]))
    with pytest.raises(TunerError, match="ground-truth depth"):
        consistency_losses(_TableNet(exact), prompt, no_gt, config=TuningConfig(mode="local", target="ground_truth"))


def test_the_tuner_reads_the_truth_from_the_keyframe_buffer_and_refuses_a_buffer_without_depth(tmp_path) -> None:
    depth = _plane_depth((0.0, 0.1, 1.0), 2.0)
    rgb = np.zeros((H, W, 3), np.uint8)
    kw = dict(rgb=rgb, pointmap=np.ones((H, W, 3), np.float32), conf=np.ones((H, W), np.float32), n_fused=1,
              frame_index=0, timestamp=0.0, intrinsics=np.array([FX, FY, CX, CY]), T_world_cam=np.eye(8)[6])
    for with_depth in (True, False):
        d = tmp_path / f"kf-{with_depth}"
        d.mkdir()
        buf = KeyframeBuffer.create(d, fields=default_layout(height=H, width=W, depth=with_depth))
        buf.append(**kw, **({"depth": depth.numpy()} if with_depth else {}))
        reader = KeyframeReader(d, role="tuner")
        src = BufferKeyframes(reader, dtype=torch.float32, device=torch.device("cpu"), truth=True)
        if with_depth:
            kf = src.get(0)
            assert kf.gt_pts is not None
            assert torch.allclose(kf.gt_pts, true_pointmap(depth, [FX, FY, CX, CY]))
            plain = BufferKeyframes(reader, dtype=torch.float32, device=torch.device("cpu")).get(0)
            assert plain.gt_pts is None  # the default target reads no depth
        else:
            with pytest.raises(TunerError) as e:
                src.get(0)
            assert str(e.value) == NO_TRUTH
        reader.close()
        buf.close()

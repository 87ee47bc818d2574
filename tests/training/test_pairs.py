import numpy as np
import pytest
import torch

from geometry.camera import camera_rays
from training.evaluate import pose_from_pointmaps, rotation_angle_deg
from training.pairs import PairConfig, pair_geometry
from training.synth_pairs import SynthSource, render_synth_chunk, synth_pair_config


@pytest.fixture(scope="module")
def chunk():
    """Three synth pairs (one apartment path, up to 10 frames apart) with the pair config that made them."""
    cfg = synth_pair_config()
    return cfg, render_synth_chunk(SynthSource(max_gap=10), cfg, seed=5, n=3)


def test_ground_truth_correspondences_point_at_the_same_surface(chunk):
    cfg, data = chunk
    depth = torch.from_numpy(data["depth"])
    geo = pair_geometry(depth[:, 0], depth[:, 1], torch.from_numpy(data["pose"]), cfg.camera())
    corr = geo["corr"]
    ok = corr >= 0
    assert float(ok.float().mean(1).min()) >= cfg.min_overlap
    p1 = torch.gather(geo["pts1"].reshape(3, -1, 3), 1, corr.clamp(min=0)[..., None].expand(-1, -1, 3))[ok]
    p2 = geo["pts2"].reshape(3, -1, 3)[ok]
    # nearest-pixel rounding: within about one pixel footprint (depth / focal) plus the 3 % visibility tolerance
    dist = (p1 - p2).norm(dim=-1) / p2[:, 2]
    assert float(dist.median()) < 0.01
    rgb = torch.from_numpy(np.ascontiguousarray(data["rgb"])).float().reshape(3, 2, -1, 3)
    c1 = torch.gather(rgb[:, 0], 1, corr.clamp(min=0)[..., None].expand(-1, -1, 3))[ok]
    c2 = rgb[:, 1][ok]
    assert float((c1 - c2).abs().mean()) < 0.4 * float((c1 - c2[torch.randperm(len(c2))]).abs().mean())


def test_umeyama_on_ground_truth_recovers_the_relative_pose(chunk):
    cfg, data = chunk
    depth = torch.from_numpy(data["depth"])
    T = torch.from_numpy(data["pose"])
    geo = pair_geometry(depth[:, 0], depth[:, 1], T, cfg.camera())
    R, t, s = pose_from_pointmaps(geo["pts2_own"], geo["pts2"])
    err = rotation_angle_deg(R.transpose(-1, -2) @ T[:, :3, :3].double())
    assert float(err.max()) < 0.05
    assert float((s - 1.0).abs().max()) < 1e-4
    assert torch.allclose(t.float(), T[:, :3, 3], atol=1e-3)


def test_camera_and_config_checks():
    cam = PairConfig(width=32, height=16, focal=20.0).camera()
    rays = camera_rays(cam)
    assert rays.shape == (16, 32, 3) and torch.allclose(rays[..., 2], torch.ones(16, 32))
    assert float(rays[..., 0].mean().abs()) < 1e-6 and float(rays[..., 1].mean().abs()) < 1e-6
    with pytest.raises(ValueError, match="multiples of 16"):
        PairConfig(width=100)
    with pytest.raises(ValueError, match="focal must be positive"):
        PairConfig(focal=0.0)
    assert PairConfig.from_meta({"width": 64, "height": 48, "max_baseline": 0.3}) == PairConfig(width=64, height=48)
